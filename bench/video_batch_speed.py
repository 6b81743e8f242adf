"""A run's video model at several training batch sizes and sizes: seconds a step and training clips a second, side by
side.

Each batch size trains its own copy of the run's weights with the run's optimizer (AdamW at the run's rate,
gradient clipping at 1.0 as the stage's trainer) on the run's own training clips. The clips' latents and the
prompt's embedding are kept in an encoding cache (the stage's `video.encoding_cache: auto`) and warmed before the
clock starts, so a timed step is what the stage's steady state runs: the transformer's forward and backward and
the optimizer's step. The rounds alternate the batch sizes, so the machine's noise hits each alike; the table
gives the median of the rounds and the ratios to the first batch size. A step at twice the batch that costs less
than twice the time sees more clips a minute; whether those clips fit the model as well as more steps is
bench/idm_decoding_gap.py's question (docs/results/policy.md).

Each `--size NAME=KEY=VALUE[,KEY=VALUE...]` adds a model of another size: the run's config with those
`backbone.params` replaced (e.g. `d128=dim=128,heads=4`), freshly initialised (its frozen parts, such as the
latent backbone's autoencoder, as the run has them), timed at every batch size beside the run's own ("run").
Its step-time ratio is the number of its steps that cost the minutes of one of the run's: the step counts of
a sweep at equal minutes.

Run: python bench/video_batch_speed.py --run RUN [--batches 4,8] [--size NAME=KEY=VALUE,...] [--steps 10] [--rounds 3]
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
import yaml
from omegaconf import OmegaConf
from torch.utils.data import default_collate

sys.path.insert(0, str(Path(__file__).resolve().parent))

from idm_decoding_gap import training_clips  # noqa: E402

from vidar.runs import load_video, video_model  # noqa: E402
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


def sized_model(run: str, cfg, params: dict[str, object]):
    """The run's video model with `params` replacing its `backbone.params`, freshly initialised."""
    unknown = sorted(set(params) - set(cfg.backbone.get("params") or {}))
    if unknown:  # the run's config is a struct: only its own keys can be replaced
        raise SystemExit(f"--size: backbone={cfg.backbone.name} has no params {unknown}; its params are "
                         f"{sorted(cfg.backbone.get('params') or {})}")
    sized = OmegaConf.merge(cfg, {"backbone": {"params": params}})
    return video_model(run, sized)


def trainable_millions(module) -> float:
    return sum(p.numel() for p in module.backbone.trainable_parameters()) / 1e6


def measure(run: str, batches: list[int], steps: int = 10, rounds: int = 3,
            sizes: dict[str, dict[str, object]] | None = None) -> list[dict]:
    """Per model size ("run", the run's own, then each of `sizes`: name -> backbone.params replaced) and batch
    size: the median seconds a step over `rounds` alternating rounds of `steps` steps, clips a second, and both as
    ratios to the run's own model at the first batch size."""
    if not batches or min(batches) < 1 or steps < 1 or rounds < 1:
        raise SystemExit(f"--batches must be positive sizes and --steps, --rounds at least 1; got batches={batches}, "
                         f"steps={steps}, rounds={rounds}")
    module, cfg = load_video(run, device="cpu")
    models = {"run": module, **{name: sized_model(run, cfg, params) for name, params in (sizes or {}).items()}}
    items = list(training_clips(run, cfg, CLIPS_PER_EPISODE))
    if len(items) < max(batches):
        raise SystemExit(f"{run} has {len(items)} training clips, fewer than the batch of {max(batches)}")
    with tempfile.TemporaryDirectory() as folder:
        trainees = []
        for name, model in models.items():  # a cache each: another size may embed the prompt at another width
            cache = EncodingCache(folder, f"video_batch_speed_{name}")
            warm_cache(model, items, cache, max(batches))
            trainees += [(name, Trainee(model, items, b, cache)) for b in batches]
        for _, trainee in trainees:
            for _ in range(WARM_STEPS):
                trainee.step()
        times: dict[tuple[str, int], list[float]] = {(name, t.batch): [] for name, t in trainees}
        for _ in range(rounds):
            for name, trainee in trainees:
                times[name, trainee.batch].append(trainee.timed(steps))
    first = statistics.median(times["run", batches[0]])
    rows = []
    for (name, b), measured in times.items():
        seconds = statistics.median(measured)
        rows.append({"size": name, "params_m": trainable_millions(models[name]), "batch": b, "s_per_step": seconds,
                     "clips_per_s": b / seconds, "step_ratio": seconds / first,
                     "clips_ratio": (b / seconds) / (batches[0] / first), "rounds": measured})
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


def model_sizes(entries: list[str]) -> dict[str, dict[str, object]]:
    """--size entries NAME=KEY=VALUE[,KEY=VALUE...] -> name -> backbone.params (values parsed as YAML: 128, [1, 2, 2])."""
    sizes = {}
    for entry in entries:
        name, _, assignments = entry.partition("=")
        pairs = [a.partition("=") for a in re.split(r",(?![^\[]*\])", assignments) if a]  # not inside [...]
        if not name or name == "run" or name in sizes or not pairs or any(not k or not eq or not v for k, eq, v in pairs):
            raise SystemExit(f"--size {entry!r}: give NAME=KEY=VALUE[,KEY=VALUE...] with a new NAME (not 'run'), e.g. "
                             "d128=dim=128,heads=4")
        sizes[name] = {k: yaml.safe_load(v) for k, _, v in pairs}
    return sizes


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a run with a trained video model and its data")
    parser.add_argument("--batches", type=batch_sizes, default="4,8", help="comma-separated training batch sizes")
    parser.add_argument("--size", action="append", default=[],
                        help="NAME=KEY=VALUE[,KEY=VALUE...]: the run's model with those backbone.params, timed too")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per batch size and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    sizes = model_sizes(args.size)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.run}'s video model, "
          f"{args.rounds} rounds of {args.steps} steps per model and batch size")
    rows = measure(args.run, args.batches, args.steps, args.rounds, sizes)
    print(f"| model | trainable params (M) | batch | s a step (median of {args.rounds}) | clips a second "
          f"| step time / run's at batch {args.batches[0]} | clips a second / run's at batch {args.batches[0]} "
          "| rounds (s a step) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['params_m']:.2f} | {r['batch']} | {r['s_per_step']:.3f} | {r['clips_per_s']:.2f} "
              f"| {r['step_ratio']:.2f} | {r['clips_ratio']:.2f} | {', '.join(f'{s:.3f}' for s in r['rounds'])} |")


if __name__ == "__main__":
    main()
