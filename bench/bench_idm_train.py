"""IDM training-step time on CPU: memory layout and torch.compile, side by side in one run.

One step is what `IDMModule.training_step` and Lightning do per batch: forward, loss (Huber, plus the mask
term for MIDM), backward, gradient clipping at 1.0 and AdamW. Each variant is timed on the same random
batch (`--batch` frames of `--size`, the `experiment=idm_table4` shape by default), median of `--steps`
steps after `--warmup` steps; the last column is the variant's speed relative to the first (eager,
contiguous NCHW, what training does today).

`--round-trip` times instead what `idm.train.codec_round_trip` (probability 0.5) adds to a ResNet step: the
round trip of half of every batch through a frame autoencoder of `experiment=cpu_policy`'s shape (width 16,
8 latent channels, 2 levels; random weights cost what trained ones do), against `precompute=true`, which pays
once for all `--frames` training frames and then reads each item's stored uint8 round trip.
Run: python bench/bench_idm_train.py [--size 72x64 --batch 16 --steps 20 --compile | --round-trip --frames 1760]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from vidar.backbones.frame_autoencoder import FrameAutoencoder
from vidar.idm.base import InverseDynamics
from vidar.idm.codec_round_trip import CodecRoundTrip
from vidar.idm.midm import MaskedIDM
from vidar.idm.resnet import ResNetIDM


def step_seconds(model: InverseDynamics, frames: torch.Tensor, actions: torch.Tensor, forward: Callable,
                 steps: int, warmup: int) -> float:
    """Median wall time of one full optimisation step of `model` through `forward`."""
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-2)
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        train_step(model, optimizer, forward(frames), actions)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def train_step(model: InverseDynamics, optimizer: torch.optim.Optimizer, output, actions: torch.Tensor) -> None:
    """What a training step does after the forward pass: loss, backward, gradient clipping at 1.0, AdamW."""
    loss, _ = model.loss(output, actions)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()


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


class _Frames(torch.utils.data.Dataset):
    """`n` random frames as items, the shape of a FrameDataset's."""

    def __init__(self, n: int, height: int, width: int) -> None:
        self.frames = torch.rand(n, 3, height, width) * 2 - 1

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        return {"frame": self.frames[index]}


def round_trip_rows(height: int, width: int, batch: int, frames: int, steps: int, warmup: int) -> list[str]:
    """Table rows: a ResNet step on rendered frames, with the batch-wise round trip, and with the precomputed one
    (its one-off cost for `frames` frames in the last column)."""
    torch.manual_seed(0)
    codec = FrameAutoencoder(width=16, latent_channels=8, levels=2).eval()
    per_batch, once = CodecRoundTrip(codec, 0.5), CodecRoundTrip(codec, 0.5, precompute=True)
    start = time.perf_counter()
    stored = once.precomputed(_Frames(frames, height, width))
    stored.prepare()
    precompute_s = time.perf_counter() - start
    actions = torch.randn(batch, 14)
    plans = {"rendered frames": lambda: stored.dataset.frames[:batch],
             "round trip on every batch": lambda: per_batch(stored.dataset.frames[:batch]),
             "round trip precomputed": lambda: torch.stack([stored[i]["frame"] for i in range(batch)])}
    models = {}
    for name in plans:
        model = ResNetIDM(depth=18)
        model.normalizer.fit(torch.randn(100, 14))
        models[name] = (model.train(), torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-2))
    times: dict[str, list[float]] = {name: [] for name in plans}
    for i in range(warmup + steps):  # the variants take turns step by step, so a slow spell of the host hits all
        for name, batch_frames in plans.items():
            model, optimizer = models[name]
            begin = time.perf_counter()
            train_step(model, optimizer, model(batch_frames()), actions)
            if i >= warmup:
                times[name].append(time.perf_counter() - begin)
    base = statistics.median(times["rendered frames"])
    rows = []
    for name in plans:
        seconds = statistics.median(times[name])
        extra = f"{precompute_s:.1f} s once for {frames} frames" if name == "round trip precomputed" else "-"
        rows.append(f"| {name} | {seconds:.3f} | {base / seconds:.2f}x | {extra} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="72x64", help="aggregated frame HxW")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile (minutes of compiling)")
    parser.add_argument("--round-trip", action="store_true", help="time the codec round trip per batch vs precomputed")
    parser.add_argument("--frames", type=int, default=1760, help="training frames the precomputed round trip covers")
    args = parser.parse_args()
    height, width = (int(v) for v in args.size.split("x"))
    if args.round_trip:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, ResNet-18, batch {args.batch} of "
              f"{height}x{width}, half of it round-tripped")
        print("| frames | step (s) | speed vs rendered frames | one-off cost |")
        print("|---|---|---|---|")
        for row in round_trip_rows(height, width, args.batch, args.frames, args.steps, args.warmup):
            print(row, flush=True)
        return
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
