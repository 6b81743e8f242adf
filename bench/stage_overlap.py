"""Two training stages side by side, one torch thread each, against each alone on two threads: the IDM's step and
a run's video model's, on the same cores.

`experiment=cpu_policy` trains its stages one after the other, each on every core. Whether two of them (the IDM
and the video model, which need only the autoencoder and the data) would finish sooner side by side depends on
how well one stage uses the second core. Each measurement is one process per stage, timed for `--seconds` of
steps after its warm-up: alone with two threads (the IDM, then the video model), and both at once with one
thread each, their timed windows started together. The rounds alternate the order of the two conditions.

- IDM: the recipe's ResNet-18 step (batch 16 of 72x64 frames, loss, backward, clipping, AdamW; random frames,
  as bench/bench_idm_train.py times it);
- video: the run's video model's training step at the run's batch on its own training clips, latents cached, as
  bench/video_batch_speed.py times it.

The last column is the work side by side does in a second, in seconds of each stage alone: the sum of the two
stages' speeds side by side as fractions of their speeds alone. Above 1, the two stages side by side finish
sooner than one after the other (at 1.3, the overlapped part takes 1/1.3 of the time).

Run: python bench/stage_overlap.py --run RUN [--seconds 60 --rounds 2]
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

STAGES = ("idm", "video")


def idm_step():
    """One optimisation step of the recipe's ResNet-18 IDM on a fixed random batch, as a callable."""
    from bench_idm_train import train_step

    from vidar.idm.resnet import ResNetIDM

    torch.manual_seed(0)
    model = ResNetIDM(depth=18)
    model.normalizer.fit(torch.randn(100, 14))
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=5e-4, weight_decay=1e-2)
    frames, actions = torch.rand(16, 3, 72, 64) * 2 - 1, torch.randn(16, 14)
    return lambda: train_step(model, optimizer, model(frames), actions)


def video_step(run: str, folder: str):
    """One training step of `run`'s video model at its batch on its training clips, latents cached in `folder`."""
    from idm_decoding_gap import training_clips
    from video_batch_speed import CLIPS_PER_EPISODE, Trainee, warm_cache

    from vidar.runs import load_video
    from vidar.video.cache import EncodingCache

    module, cfg = load_video(run, device="cpu")
    items = list(training_clips(run, cfg, CLIPS_PER_EPISODE))
    batch = int(cfg.data.batch_size)
    cache = EncodingCache(folder, "stage_overlap")
    warm_cache(module, items, cache, batch)
    return Trainee(module, items, batch, cache).step


def timed(stage: str, run: str, folder: str, threads: int, seconds: float, start, results) -> None:
    """Worker: build the stage's step, warm it up, wait for `start` (a barrier), then report steps a second."""
    torch.set_num_threads(threads)
    step = idm_step() if stage == "idm" else video_step(run, folder)
    for _ in range(2):
        step()
    start.wait()
    begin, steps = time.perf_counter(), 0
    while time.perf_counter() - begin < seconds:
        step()
        steps += 1
    results.put((stage, steps / (time.perf_counter() - begin)))


def condition(stages: tuple[str, ...], threads: int, run: str, folder: str, seconds: float) -> dict[str, float]:
    """Steps a second of each of `stages`, run at once in their own processes with `threads` threads each."""
    context = multiprocessing.get_context("spawn")
    start, results = context.Barrier(len(stages)), context.Queue()
    workers = [context.Process(target=timed, args=(s, run, folder, threads, seconds, start, results)) for s in stages]
    for worker in workers:
        worker.start()
    rates = dict(results.get(timeout=seconds + 900) for _ in stages)
    for worker in workers:
        worker.join()
        if worker.exitcode != 0:
            raise SystemExit(f"a {stages} worker failed (exit code {worker.exitcode})")
    return rates


def measure(run: str, seconds: float, rounds: int) -> dict[str, list[float]]:
    """Per round: each stage alone on two threads, and both side by side on one thread each (alternating order)."""
    rates: dict[str, list[float]] = {f"{s} {c}": [] for c in ("alone", "side by side") for s in STAGES}
    with tempfile.TemporaryDirectory() as folder:
        for r in range(rounds):
            plan = ("alone", "side by side") if r % 2 == 0 else ("side by side", "alone")
            for name in plan:
                if name == "alone":
                    measured = {**condition(("idm",), 2, run, folder, seconds),
                                **condition(("video",), 2, run, folder, seconds)}
                else:
                    measured = condition(STAGES, 1, run, folder, seconds)
                for stage, rate in measured.items():
                    rates[f"{stage} {name}"].append(rate)
                print(f"round {r + 1}, {name}: " + ", ".join(f"{s} {v:.3f} steps/s" for s, v in measured.items()),
                      flush=True)
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a run with a trained video model and its data")
    parser.add_argument("--seconds", type=float, default=60.0, help="timed seconds of steps per measurement")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    rates = measure(args.run, args.seconds, args.rounds)
    median = {key: statistics.median(values) for key, values in rates.items()}
    shares = {s: median[f"{s} side by side"] / median[f"{s} alone"] for s in STAGES}
    print(f"\n{args.run}: median of {args.rounds} rounds of {args.seconds:g} s")
    print("| stage | s a step alone, 2 threads | s a step side by side, 1 thread each | speed side by side / alone |")
    print("|---|---|---|---|")
    for s in STAGES:
        print(f"| {s} | {1 / median[f'{s} alone']:.3f} | {1 / median[f'{s} side by side']:.3f} | {shares[s]:.2f} |")
    print(f"work side by side in a second, in seconds of each stage alone: {sum(shares.values()):.2f}")


if __name__ == "__main__":
    main()
