#!/usr/bin/env python3
"""PyTorch side of `surgmoe bench infer --preset paper`: LeRobot's own ACT, same architecture.

Vision only (observation.images.left / right at 240x320), action 4, LeRobot defaults (D 512, 8 heads,
FF 3200, 4 encoder / 1 decoder / 4 VAE layers, latent 32, chunk 100), eval mode, no_grad, float32,
one stereo prediction per call, torch threads = the machine's cores. Prints p50 / p99 like the Rust
benchmark. Dev-time tool: LeRobot 0.4.4 on Python 3.11 (see scripts/lerobot_act_parity.py).

    ~/.cache/surgmoe/lerobot-venv/bin/python scripts/bench_lerobot_act.py [--iterations 20]
"""

import argparse
import os
import time

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    shape = (3, args.height, args.width)
    config = ACTConfig(
        input_features={
            "observation.images.left": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
            "observation.images.right": PolicyFeature(type=FeatureType.VISUAL, shape=shape),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(4,))},
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = ACTPolicy(config).eval()
    params = sum(p.numel() for p in policy.parameters())
    batch = {
        "observation.images.left": torch.rand(1, *shape),
        "observation.images.right": torch.rand(1, *shape),
        "observation.state": torch.zeros(1, 1),
    }
    times = []
    with torch.inference_mode():
        for _ in range(3):
            policy.predict_action_chunk(batch)
        for _ in range(args.iterations):
            t = time.perf_counter()
            policy.predict_action_chunk(batch)
            times.append((time.perf_counter() - t) * 1e3)
    times = np.sort(np.array(times))
    p50 = float(np.percentile(times, 50))
    p99 = float(np.percentile(times, 99))
    print(f"pytorch {torch.__version__} lerobot ACT ({params} parameters) 2x{args.height}x{args.width} chunk 100, "
          f"{args.iterations} iterations on {args.threads} threads")
    print(f"  latency p50 {p50:.2f} ms  p99 {p99:.2f} ms  mean {times.mean():.2f} ms  ->  {1e3 / p50:.1f} Hz (p50)")


if __name__ == "__main__":
    main()
