#!/usr/bin/env python3
"""LeRobot interoperability check for our checkpoints' processors (dev-time tool).

    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/check_lerobot_checkpoint.py DIR

Loads DIR's `policy_preprocessor.json` and `policy_postprocessor.json` with LeRobot's own
`PolicyProcessorPipeline.from_pretrained` (LeRobot 0.4.4), then checks what they do against the
statistics we wrote: the preprocessor normalises each eye with that eye's statistics and the
action with the action's, the postprocessor un-normalises the action. Exits non-zero on any
difference, printing it.
"""

import sys

import torch
from safetensors.torch import load_file

from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import (
    batch_to_transition,
    policy_action_to_transition,
    transition_to_batch,
    transition_to_policy_action,
)

PRE_STATS = "policy_preprocessor_step_3_normalizer_processor.safetensors"
POST_STATS = "policy_postprocessor_step_0_unnormalizer_processor.safetensors"


def main(root: str) -> int:
    pre = PolicyProcessorPipeline.from_pretrained(
        root,
        config_filename="policy_preprocessor.json",
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    post = PolicyProcessorPipeline.from_pretrained(
        root,
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    stats = load_file(f"{root}/{PRE_STATS}")
    post_stats = load_file(f"{root}/{POST_STATS}")
    failures = []

    def close(name, got, want):
        if got.shape != want.shape or not torch.allclose(got, want, atol=1e-5, rtol=1e-5):
            failures.append(f"{name}: got {got.flatten()[:6].tolist()}, want {want.flatten()[:6].tolist()}")

    generator = torch.Generator().manual_seed(0)
    eyes = {}
    for eye in ("left", "right"):
        key = f"observation.images.{eye}"
        shape = pre.steps[3].features[key].shape
        eyes[key] = torch.rand(shape, generator=generator)
    action_dim = stats["action.mean"].shape[0]
    action = torch.rand(action_dim, generator=generator)
    batch = pre({**eyes, "action": action, "task": "grasp and retract"})
    for key, image in eyes.items():
        want = (image - stats[f"{key}.mean"]) / (stats[f"{key}.std"] + 1e-8)
        close(key, batch[key][0], want)
    close("action (normalised)", batch["action"][0], (action - stats["action.mean"]) / (stats["action.std"] + 1e-8))
    out = post(torch.zeros(1, action_dim))
    close("action (un-normalised zero)", out[0], post_stats["action.mean"])
    if failures:
        print("LeRobot's processors disagree with the checkpoint:", *failures, sep="\n  ")
        return 1
    print(
        f"ok: LeRobot loads both processors of {root} ({len(pre.steps)} + {len(post.steps)} steps), "
        f"per-eye image statistics and action (un)normalisation as written"
    )
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
