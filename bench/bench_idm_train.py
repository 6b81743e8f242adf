"""IDM training-step time on CPU: memory layout and torch.compile, side by side in one run.

One step is what `IDMModule.training_step` and Lightning do per batch: forward, loss (Huber, plus the mask
term for MIDM), backward, gradient clipping at 1.0 and AdamW. Each variant is timed on the same random
batch (`--batch` frames of `--size`, the `experiment=idm_table4` shape by default), median of `--steps`
steps after `--warmup` steps; the last column is the variant's speed relative to the first (eager,
contiguous NCHW, what training does today).
Run: python bench/bench_idm_train.py [--size 72x64 --batch 16 --steps 20 --compile]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from vidar.idm.base import InverseDynamics
from vidar.idm.midm import MaskedIDM
from vidar.idm.resnet import ResNetIDM


def step_seconds(model: InverseDynamics, frames: torch.Tensor, actions: torch.Tensor, forward: Callable,
                 steps: int, warmup: int) -> float:
    """Median wall time of one full optimisation step of `model` through `forward`."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-2)
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        loss, _ = model.loss(forward(frames), actions)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def variants(make: Callable[[], InverseDynamics], compile_too: bool) -> dict[str, tuple[InverseDynamics, Callable, bool]]:
    """name -> (fresh model, forward callable, channels-last input) for each layout / compile choice."""
    out = {}
    eager = make()
    out["eager, NCHW"] = (eager, eager, False)
    last = make().to(memory_format=torch.channels_last)
    out["eager, channels-last"] = (last, last, True)
    if compile_too:
        compiled = make()
        out["torch.compile, NCHW"] = (compiled, torch.compile(compiled), False)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="72x64", help="aggregated frame HxW")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compiling)")
    args = parser.parse_args()
    height, width = (int(v) for v in args.size.split("x"))
    models: dict[str, Callable[[], InverseDynamics]] = {
        "resnet (depth 18)": lambda: ResNetIDM(depth=18),
        "midm (width 16, depth 18)": lambda: MaskedIDM(width=16, depth=18),
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch} of {height}x{width}")
    print("| model | variant | step (s) | speed vs eager NCHW |")
    print("|---|---|---|---|")
    for name, make in models.items():
        torch.manual_seed(0)
        frames = torch.rand(args.batch, 3, height, width) * 2 - 1
        actions = torch.randn(args.batch, 14)
        base = None
        for variant, (model, forward, channels_last) in variants(make, args.compile).items():
            model.normalizer.fit(torch.randn(100, 14))
            model.train()
            x = frames.contiguous(memory_format=torch.channels_last) if channels_last else frames
            seconds = step_seconds(model, x, actions, forward, args.steps, args.warmup)
            base = base or seconds
            print(f"| {name} | {variant} | {seconds:.3f} | {base / seconds:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
