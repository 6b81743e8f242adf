"""A run's video model at several training batch sizes: seconds a step and training clips a second, side by side.

Each batch size trains its own copy of the run's weights with the run's optimizer (AdamW at the run's rate,
gradient clipping at 1.0 as the stage's trainer) on the run's own training clips. The clips' latents and the
prompt's embedding are kept in an encoding cache (the stage's `video.encoding_cache: auto`) and warmed before the
clock starts, so a timed step is what the stage's steady state runs: the transformer's forward and backward and
the optimizer's step. The rounds alternate the batch sizes, so the machine's noise hits each alike; the table
gives the median of the rounds and the ratios to the first batch size. A step at twice the batch that costs less
than twice the time sees more clips a minute; whether those clips fit the model as well as more steps is
bench/idm_decoding_gap.py's question (docs/results/policy.md).

Run: python bench/video_batch_speed.py --run RUN [--batches 4,8] [--steps 10] [--rounds 3]
"""

from __future__ import annotations

import argparse
import copy
import itertools
import re
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
from torch.utils.data import default_collate

sys.path.insert(0, str(Path(__file__).resolve().parent))

from idm_decoding_gap import training_clips  # noqa: E402

from vidar.runs import load_video  # noqa: E402
from vidar.video.cache import EncodingCache  # noqa: E402

WARM_STEPS = 2  # the allocator's first steps, not timed
CLIPS_PER_EPISODE = 4  # evenly spread fixed starts per training episode


class Trainee:
    """One copy of the run's video model with its own optimizer, stepping through the clips `batch` at a time."""

    def __init__(self, module, items: list[dict], batch: int, cache: EncodingCache):
        self.module = copy.deepcopy(module).train()
        self.module.encoding_cache = cache
        optimizers = self.module.configure_optimizers()
        self.optimizer, self.scheduler = optimizers["optimizer"], optimizers["lr_scheduler"]["scheduler"]
        self.batch = batch
        self.batches = itertools.cycle([default_collate(items[i:i + batch])
                                        for i in range(0, len(items) - batch + 1, batch)])
        self.clips_seen = 0

    def step(self) -> float:
        batch = next(self.batches)
        with warnings.catch_warnings():  # the stage's own step; outside a Trainer its self.log() only warns
            warnings.filterwarnings("ignore", message=re.escape("You are trying to `self.log()`"))
            loss = self.module.training_step(batch, 0)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
        self.optimizer.step()
        self.scheduler.step()
        self.clips_seen += batch["video"].shape[0]
        return loss.item()

    def timed(self, steps: int) -> float:
        """Seconds a step over `steps` steps."""
        start = time.perf_counter()
        for _ in range(steps):
            self.step()
        return (time.perf_counter() - start) / steps


def warm_cache(module, items: list[dict], cache: EncodingCache, chunk: int) -> None:
    """Every clip's latents and the prompts' embeddings (with the empty prompt of guidance dropout) into `cache`."""
    module.encoding_cache = cache
    with torch.no_grad():
        for i in range(0, len(items), chunk):
            batch = default_collate(items[i:i + chunk])
            module.encode_video(batch["video"], batch["clip_key"])
            module.encode_text([*batch["prompt"], ""])


def measure(run: str, batches: list[int], steps: int = 10, rounds: int = 3) -> list[dict]:
    """Per batch size: the median seconds a step over `rounds` alternating rounds of `steps` steps, clips a second,
    and both as ratios to the first batch size's."""
    if not batches or min(batches) < 1 or steps < 1 or rounds < 1:
        raise SystemExit(f"--batches must be positive sizes and --steps, --rounds at least 1; got batches={batches}, "
                         f"steps={steps}, rounds={rounds}")
    module, cfg = load_video(run, device="cpu")
    items = list(training_clips(run, cfg, CLIPS_PER_EPISODE))
    if len(items) < max(batches):
        raise SystemExit(f"{run} has {len(items)} training clips, fewer than the batch of {max(batches)}")
    with tempfile.TemporaryDirectory() as folder:
        cache = EncodingCache(folder, "video_batch_speed")
        warm_cache(module, items, cache, max(batches))
        trainees = [Trainee(module, items, b, cache) for b in batches]
        for trainee in trainees:
            for _ in range(WARM_STEPS):
                trainee.step()
        times: dict[int, list[float]] = {b: [] for b in batches}
        for _ in range(rounds):
            for trainee in trainees:
                times[trainee.batch].append(trainee.timed(steps))
    first = statistics.median(times[batches[0]])
    rows = []
    for b in batches:
        seconds = statistics.median(times[b])
        rows.append({"batch": b, "s_per_step": seconds, "clips_per_s": b / seconds, "step_ratio": seconds / first,
                     "clips_ratio": (b / seconds) / (batches[0] / first), "rounds": times[b]})
    return rows


def batch_sizes(text: str) -> list[int]:
    """--batches: comma-separated positive integers."""
    try:
        sizes = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive batch sizes such as 4,8; got '{text}'")
    return sizes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a run with a trained video model and its data")
    parser.add_argument("--batches", type=batch_sizes, default="4,8", help="comma-separated training batch sizes")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per batch size and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.run}'s video model, "
          f"{args.rounds} rounds of {args.steps} steps per batch size")
    rows = measure(args.run, args.batches, args.steps, args.rounds)
    print(f"| batch | s a step (median of {args.rounds}) | clips a second | step time / batch {args.batches[0]}'s "
          f"| clips a second / batch {args.batches[0]}'s | rounds (s a step) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['s_per_step']:.3f} | {r['clips_per_s']:.2f} | {r['step_ratio']:.2f} "
              f"| {r['clips_ratio']:.2f} | {', '.join(f'{s:.3f}' for s in r['rounds'])} |")


if __name__ == "__main__":
    main()
