#!/usr/bin/env python3
"""LeRobot loads an ACT checkpoint we exported (dev-time tool; never a runtime dependency).

    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/check_lerobot_act_load.py DIR CASE.json

DIR is `surgmoe models export-lerobot` output. CASE.json holds normalised input images
("left", "right": nested lists (B, 3, H, W)) and our model's chunk for them ("chunk": (B, K, 4):
dx, dy, dz, gripper logit), written by the end-to-end test. Loads DIR with LeRobot's own
`ACTPolicy.from_pretrained` (strict), predicts the chunk and compares within 1e-4; prints "ok: ..."
or the difference, exits non-zero on a difference.
"""

import json
import sys

import torch

from lerobot.policies.act.modeling_act import ACTPolicy


def main(root: str, case_path: str) -> int:
    policy = ACTPolicy.from_pretrained(root)
    policy.eval()
    with open(case_path) as f:
        case = json.load(f)
    left = torch.tensor(case["left"], dtype=torch.float32)
    right = torch.tensor(case["right"], dtype=torch.float32)
    batch = {
        "observation.images.left": left,
        "observation.images.right": right,
        # LeRobot 0.4.4 takes the zero latent's device from observation.state even without a
        # state feature.
        "observation.state": torch.zeros(left.shape[0], 1),
    }
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch)
    want = torch.tensor(case["chunk"], dtype=torch.float32)
    if chunk.shape != want.shape:
        print(f"shape: LeRobot {tuple(chunk.shape)}, ours {tuple(want.shape)}")
        return 1
    diff = (chunk - want).abs().max().item()
    if diff > 1e-4:
        print(f"LeRobot's chunk differs from ours by {diff:.3g}")
        return 1
    print(f"ok: ACTPolicy.from_pretrained loaded {root}; chunk {tuple(chunk.shape)} within {diff:.2g} of ours")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__)
        sys.exit(2)
    sys.exit(main(sys.argv[1], sys.argv[2]))
