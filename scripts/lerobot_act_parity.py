#!/usr/bin/env python3
"""Writes the LeRobot ACT parity fixture (dev-time tool; never a runtime dependency).

Builds LeRobot's own ACT (vision only: observation.images.left / observation.images.right, action of
4 = dx, dy, dz, gripper), fills every parameter and buffer with a deterministic integer-hash formula
(so that no weights need committing: the Rust test computes the same numbers), runs it on hashed
inputs, and writes the config and the action chunk to models/tests/fixtures/lerobot_act_parity.json.
The Rust test `models/tests/lerobot_parity.rs` rebuilds the same weights and must reproduce the chunk
within 1e-4.

Usage (LeRobot 0.4.4 on Python 3.11, or >= 0.5 on 3.12):
    python3.11 -m venv ~/.cache/surgmoe/lerobot-venv
    ~/.cache/surgmoe/lerobot-venv/bin/pip install lerobot==0.4.4
    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/lerobot_act_parity.py [--save-checkpoint DIR]

The formula (also in models/src/hashinit.rs):
    s = fnv1a32(name); x = ((i + 1) * 0x9E3779B1 + s) mod 2^32; x = murmur3_fmix32(x); u = x / 2^32
    running_var: 0.5 + u; running_mean: 0.2 (2u - 1); other 1-D weights: 1 + 0.2 (2u - 1);
    other 1-D tensors: 0.2 (2u - 1); >= 2-D: (2u - 1) sqrt(3 / fan_in), fan_in = numel / shape[0].
    vae_encoder_pos_enc keeps LeRobot's own sine table.
"""

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
CONFIG = dict(
    dim_model=32,
    n_heads=4,
    dim_feedforward=64,
    n_encoder_layers=2,
    n_decoder_layers=1,
    n_vae_encoder_layers=1,
    latent_dim=8,
    chunk_size=6,
    image_height=64,
    image_width=96,
    batch=2,
)


def fnv1a32(name: str) -> int:
    h = 0x811C9DC5
    for byte in name.encode():
        h ^= byte
        h = (h * 0x01000193) & 0xFFFFFFFF
    return h


def hash_uniform(name: str, n: int) -> np.ndarray:
    i = np.arange(n, dtype=np.uint64)
    x = ((i + np.uint64(1)) * np.uint64(0x9E3779B1) + np.uint64(fnv1a32(name))) & np.uint64(0xFFFFFFFF)
    x ^= x >> np.uint64(16)
    x = (x * np.uint64(0x85EBCA6B)) & np.uint64(0xFFFFFFFF)
    x ^= x >> np.uint64(13)
    x = (x * np.uint64(0xC2B2AE35)) & np.uint64(0xFFFFFFFF)
    x ^= x >> np.uint64(16)
    return x.astype(np.float64) / 2.0**32


def hash_tensor(name: str, shape) -> torch.Tensor:
    n = int(np.prod(shape))
    u = hash_uniform(name, n)
    if name.endswith("running_var"):
        v = 0.5 + u
    elif name.endswith("running_mean"):
        v = 0.2 * (2 * u - 1)
    elif len(shape) == 1 and name.endswith(".weight"):
        v = 1 + 0.2 * (2 * u - 1)
    elif len(shape) == 1:
        v = 0.2 * (2 * u - 1)
    else:
        fan_in = n // shape[0]
        v = (2 * u - 1) * np.sqrt(3.0 / fan_in)
    return torch.from_numpy(v.astype(np.float32).reshape(shape))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    root = pathlib.Path(__file__).resolve().parent.parent
    parser.add_argument("--out", default=root / "models/tests/fixtures/lerobot_act_parity.json", type=pathlib.Path)
    parser.add_argument("--save-checkpoint", type=pathlib.Path, help="also save_pretrained() the policy here")
    args = parser.parse_args()

    c = CONFIG
    image_shape = (3, c["image_height"], c["image_width"])
    config = ACTConfig(
        input_features={
            "observation.images.left": PolicyFeature(type=FeatureType.VISUAL, shape=image_shape),
            "observation.images.right": PolicyFeature(type=FeatureType.VISUAL, shape=image_shape),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        chunk_size=c["chunk_size"],
        n_action_steps=c["chunk_size"],
        dim_model=c["dim_model"],
        n_heads=c["n_heads"],
        dim_feedforward=c["dim_feedforward"],
        n_encoder_layers=c["n_encoder_layers"],
        n_decoder_layers=c["n_decoder_layers"],
        n_vae_encoder_layers=c["n_vae_encoder_layers"],
        latent_dim=c["latent_dim"],
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = ACTPolicy(config)
    state = policy.state_dict()
    filled = {}
    for name, tensor in state.items():
        if name == "model.vae_encoder_pos_enc":
            filled[name] = tensor
        else:
            filled[name] = hash_tensor(name, tuple(tensor.shape))
    policy.load_state_dict(filled, strict=True)
    policy.eval()

    b = c["batch"]
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    batch = {}
    for eye in ("left", "right"):
        shape = (b, *image_shape)
        raw = torch.from_numpy(hash_uniform(f"input.{eye}", int(np.prod(shape))).astype(np.float32).reshape(shape))
        batch[f"observation.images.{eye}"] = (raw - mean) / (std + 1e-8)
    # LeRobot 0.4.4 takes the zero latent's device from observation.state even without a state feature.
    batch["observation.state"] = torch.zeros(b, 1)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch)

    import lerobot

    fixture = {
        "lerobot_version": lerobot.__version__,
        "torch_version": torch.__version__,
        "config": c,
        "parameter_count": sum(p.numel() for p in policy.parameters()),
        "tensor_names": sorted(state.keys()),
        "image_mean": IMAGENET_MEAN,
        "image_std": IMAGENET_STD,
        "actions": chunk.numpy().astype(np.float64).round(7).tolist(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(fixture, indent=1) + "\n")
    print(f"wrote {args.out}: chunk {tuple(chunk.shape)}, {fixture['parameter_count']} parameters")
    if args.save_checkpoint:
        policy.save_pretrained(args.save_checkpoint)
        print(f"saved the LeRobot checkpoint to {args.save_checkpoint}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
