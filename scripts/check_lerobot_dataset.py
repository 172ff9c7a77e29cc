#!/usr/bin/env python3
"""LeRobot interoperability checks for our datasets (dev-time tool).

    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/check_lerobot_dataset.py DIR
        loads a dataset we wrote with LeRobot itself and prints what it sees; exits non-zero if
        LeRobot cannot load it or a frame does not look as we wrote it.
    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/check_lerobot_dataset.py --write-with-lerobot DIR
        writes a small dataset with our features through LeRobot's own writer, for
        `surgmoe dataset info DIR` (our reader) to load.
"""

import sys

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def write_with_lerobot(root: str) -> int:
    import numpy as np

    image = {"dtype": "image", "shape": (48, 64, 3), "names": ["height", "width", "channels"]}
    features = {
        "observation.images.left": image,
        "observation.images.right": image,
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "gripper"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "phase": {"dtype": "int64", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("local/written-by-lerobot", fps=30, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for episode in range(3):
        for t in range(10):
            ds.add_frame({
                "observation.images.left": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                "observation.images.right": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                "action": np.array([0.001 * t, 0.0, -0.001, float(t > 4)], dtype=np.float32),
                "observation.state": np.array([0.0, 0.0, 0.1, float(t > 4)], dtype=np.float32),
                "phase": np.array([t // 2], dtype=np.int64),
                "task": "grasp and retract",
            })
        ds.save_episode()
    ds.finalize()
    print(f"LeRobot wrote {root}: {ds.num_episodes} episodes, {ds.num_frames} frames")
    return 0


def main() -> int:
    if sys.argv[1] == "--write-with-lerobot":
        return write_with_lerobot(sys.argv[2])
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
