#!/usr/bin/env python3
"""Loads a dataset we wrote with LeRobot itself and prints what it sees (dev-time tool).

    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/check_lerobot_dataset.py DIR

Exits non-zero if LeRobot cannot load it or if a frame does not look as we wrote it.
"""

import sys

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main() -> int:
    root = sys.argv[1]
    ds = LeRobotDataset("local/surgmoe", root=root)
    print(f"LeRobot loaded {root}: {ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}")
    print(f"features: {sorted(ds.features)}")
    last = ds[len(ds) - 1]
    first = ds[0]
    for key in ("observation.images.left", "observation.images.right"):
        img = first[key]
        assert img.dtype == torch.float32 and img.shape[0] == 3 and 0.0 <= float(img.min()) <= float(img.max()) <= 1.0, key
        print(f"{key}: {tuple(img.shape)} in [{float(img.min()):.3f}, {float(img.max()):.3f}]")
    assert first["action"].shape == (4,), first["action"].shape
    assert int(last["episode_index"]) == ds.num_episodes - 1
    print(f"action[0] {first['action'].tolist()}, phase {int(first['phase'])}, task {first['task']!r}")
    phases = torch.stack([ds.hf_dataset[i]["phase"] for i in range(len(ds))])
    print(f"phase counts: {torch.bincount(phases.flatten(), minlength=5).tolist()}")
    assert isinstance(first["task"], str) and first["task"], "task string lost"
    print("ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
