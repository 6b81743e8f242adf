"""IDM inference speed: frames per second of ResNet and MIDM at batch 1 and 60, side by side.

Goal (issue 4): MIDM decodes a 60-frame chunk in under a tenth of the 7.5 s the chunk lasts at 8 fps.
Each model runs at inference precision "32" and "bf16" (`InverseDynamics.predict(frames, precision)`,
channels-last input in both); MIDM also with `mask_stride=2` (its U-Net on the 2x-pooled frame).
The last column is the largest bf16-vs-float32 difference of the predictions, in z-scores.
Run: python bench/bench_idm.py [--sizes 180x160 72x64 --reps 5]
"""

from __future__ import annotations

import argparse
import time

import torch

from vidar.idm.base import InverseDynamics
from vidar.idm.midm import MaskedIDM
from vidar.idm.resnet import ResNetIDM


def frames_per_second(model: InverseDynamics, frames: torch.Tensor, precision: str, reps: int) -> float:
    """Best-of-`reps` throughput of `predict` on `frames` (the normaliser fitted on random actions)."""
    model.predict(frames, precision)  # warm-up
    best = float("inf")
    for _ in range(reps):
        start = time.perf_counter()
        model.predict(frames, precision)
        best = min(best, time.perf_counter() - start)
    return len(frames) / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", nargs="+", default=["180x160", "72x64"], help="aggregated frame HxW")
    parser.add_argument("--reps", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    models = {
        "resnet (depth 18)": ResNetIDM(depth=18),
        "midm (width 16, depth 18)": MaskedIDM(width=16, depth=18),
        "midm (width 16, depth 18, mask_stride 2)": MaskedIDM(width=16, depth=18, mask_stride=2),
    }
    for model in models.values():
        model.normalizer.fit(torch.randn(100, 14))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("| frame HxW | model | precision | fps batch 1 | fps batch 60 | 60-frame chunk (s) | chunk / 7.5 s "
          "| max bf16 diff (z) |")
    print("|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        height, width = (int(v) for v in size.split("x"))
        frames = torch.rand(60, 3, height, width) * 2 - 1
        for name, model in models.items():
            z = model.normalizer.std
            diff = ((model.predict(frames, "bf16") - model.predict(frames)).abs() / z).max().item()
            for precision in ("32", "bf16"):
                single = frames_per_second(model, frames[:1], precision, args.reps)
                chunk = frames_per_second(model, frames, precision, args.reps)
                print(f"| {height}x{width} | {name} | {precision} | {single:.1f} | {chunk:.1f} | {60 / chunk:.3f} | "
                      f"{60 / chunk / 7.5:.3f} | {diff if precision == 'bf16' else 0:.3f} |")


if __name__ == "__main__":
    main()
