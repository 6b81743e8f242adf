"""Test-time scaling's raw material: how far apart the K candidates of one observation are, and how good, for each
sampler setting (the deterministic ODE samplers and stochastic Euler at `policy.eta`).

For each held-out clip of the run's target data (as `bench/idm_decoding_gap.py` picks them: the run's
`data.val_episodes` last episodes, `--clips` evenly spread clips each) and each `--setting NAME=SAMPLER:ETA`, the
run's video model imagines `--candidates` futures from the clip's first frame and prompt (seeds 0..K-1, `--steps`
steps, the run's guidance and shift) and the run's IDM reads each imagined frame. Per setting, averaged over clips:
- spread: the mean distance between two candidates' decoded actions, in % of each joint's range (the
  `consensus` reranker's distance; frames 1..T-1, joints averaged): what a reranker has to choose between;
- PSNR between candidates: the mean PSNR of one candidate's frames against another's (higher: more alike);
- PSNR: the imagined frames against the real future (mean over candidates);
- L1 mean: the decoded actions against the recorded ones (real units, mean over candidates: a random pick's
  expectation), L1 best of K: the candidate closest to the recorded actions, a pick no reranker can beat on this
  clip's recorded future, and L1 of the mean of K: the K candidates' decoded actions averaged frame by frame;
- shared error: the share of a candidate's squared decoding error that all K share (the error of their mean,
  less its sampling part: |mean - recorded|^2 - s^2 / K, s^2 the candidates' variance about their mean, over
  the mean squared error of one candidate): what no choice among them, nor their mean, can remove;
- with `--rerankers`, L1 of each reranker's pick (`vidar.rerank`, built as the policy builds it, the run's IDM
  decoding), paired against L1 mean: an offline view of whether it finds the better candidates.
Each setting but the first is paired clip by clip against the first (mean difference and 95% bootstrap interval).
Nothing trains; CPU threads are torch's.

Run: python bench/candidate_spread.py --run RUN [--setting unipc=unipc:0 --setting eta1=euler:1 ...]
     [--candidates 4 --clips 4 --steps 10] [--rerankers progress,consensus,action,heuristic]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np
import torch

from vidar.runs import load_idm, load_video, run_embodiment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from cpu_policy import paired  # noqa: E402
from idm_decoding_gap import clips  # noqa: E402

DEFAULT_SETTINGS = ("unipc=unipc:0", "euler=euler:0", "eta0.5=euler:0.5", "eta1=euler:1")
METRICS = ("spread_pct", "psnr_between", "psnr", "l1_mean", "l1_best", "l1_of_mean", "shared_error_pct")


def parse_setting(entry: str) -> tuple[str, str, float]:
    """NAME=SAMPLER:ETA -> (name, sampler, eta)."""
    name, _, spec = entry.partition("=")
    sampler, _, eta = spec.partition(":")
    try:
        return name, sampler, float(eta or 0.0)
    except ValueError:
        raise SystemExit(f"--setting {entry!r}: give NAME=SAMPLER:ETA, e.g. eta1=euler:1") from None


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR (dB) of frames in [-1, 1]."""
    error = float(((a - b) ** 2).mean())
    return 10 * float(np.log10(4 / max(error, 1e-10)))


def per_clip(videos: torch.Tensor, reads: torch.Tensor, real: torch.Tensor, actions: torch.Tensor,
             joint_range: torch.Tensor) -> dict[str, float]:
    """One clip's metrics from its K imagined videos [K, T-1, 3, H, W], their reads [K, T-1, A], the real
    frames [T-1, 3, H, W] and the recorded actions [T-1, A]."""
    k = videos.shape[0]
    pairs = list(itertools.combinations(range(k), 2))
    unit = reads / joint_range
    l1 = (reads - actions).abs().mean(dim=(1, 2))  # [K]
    return {
        "spread_pct": 100 * float(np.mean([(unit[i] - unit[j]).abs().mean() for i, j in pairs])) if pairs else 0.0,
        "psnr_between": float(np.mean([psnr(videos[i], videos[j]) for i, j in pairs])) if pairs else float("inf"),
        "psnr": float(np.mean([psnr(videos[i], real) for i in range(k)])),
        "l1_mean": float(l1.mean()),
        "l1_best": float(l1.min()),
        "l1_of_mean": float((reads.mean(0) - actions).abs().mean()),
        "shared_error_pct": 100 * shared_error(reads, actions),
    }


def shared_error(reads: torch.Tensor, actions: torch.Tensor) -> float:
    """The share of one candidate's mean squared error [K, T, A] against `actions` [T, A] that the K candidates
    share: (|mean - actions|^2 - s^2 / K) / MSE, with s^2 the unbiased variance of the candidates about their mean
    (the identity mean_k |c_k - a|^2 = |mean - a|^2 + (K - 1) / K s^2 splits the error in two)."""
    k = reads.shape[0]
    mean = reads.mean(0)
    mse = float(((reads - actions) ** 2).mean())
    variance = float(((reads - mean) ** 2).sum(0).mean()) / max(k - 1, 1)
    return (float(((mean - actions) ** 2).mean()) - variance / k) / max(mse, 1e-12)


def picks_l1(rerankers: dict, videos: torch.Tensor, first: torch.Tensor, prompt: str, reads: torch.Tensor,
             actions: torch.Tensor, decode, fps: float, spec) -> dict[str, float]:
    """Each reranker's pick among one clip's K videos [K, T, 3, H, W] (frame 0 the observation `first`) and the L1
    of its decoded actions [K, T-1, A] against the recorded ones [T-1, A]."""
    from vidar.rerank.base import Candidates, checked_ranking

    l1 = (reads - actions).abs().mean(dim=(1, 2))
    candidates = Candidates(videos, first, prompt, fps, spec, decode=decode)  # decoded once, for every reranker
    return {f"l1_pick_{name}": float(l1[checked_ranking(reranker, candidates).best])
            for name, reranker in rerankers.items()}


def measure(run: str, settings: list[tuple[str, str, float]], candidates: int = 4, per_episode: int = 4,
            steps: int = 10, rerankers: tuple[str, ...] = ()) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """(setting name -> metric -> mean over clips, with `<metric> - <first setting>` paired intervals for the
    others, and for each of `rerankers` `l1_pick_<name>` and its `l1_pick_<name> - l1_mean` clip by clip;
    {clips, sample_s per setting})."""
    from vidar import builders
    from vidar.paths import config_dir
    from vidar.policies.frames import FrameDecoder
    from omegaconf import OmegaConf

    module, cfg = load_video(run, device="cpu")
    idm, _ = load_idm(run, device="cpu")
    items = clips(run, cfg, per_episode)
    spec = run_embodiment(run, cfg)
    judges = {name: builders.build_test_time_reranker(OmegaConf.load(config_dir() / "reranker" / f"{name}.yaml"), run)
              for name in rerankers}
    decode = FrameDecoder(idm)
    limits = spec.action_limits
    if limits is None:
        raise SystemExit(f"{run}'s embodiment gives no joint limits: the spread is measured in fractions of them")
    joint_range = (torch.tensor(limits[1]) - torch.tensor(limits[0])).float().clamp_min(1e-6)
    real = torch.stack([item["video"] for item in items])  # [B, T, 3, H, W]
    actions = torch.stack([item["actions"] for item in items]).float()
    prompts = [item["prompt"] for item in items]
    scores: dict[str, dict[str, np.ndarray]] = {}
    info: dict[str, float] = {"clips": len(items)}
    for name, sampler, eta in settings:
        start = time.perf_counter()
        with torch.no_grad():
            pipeline = module.pipeline(steps=steps, sampler=sampler, eta=eta)
            states = torch.stack([item["qpos"][0] for item in items]) if pipeline.uses_state else None
            videos = pipeline(real[:, 0], prompts, real.shape[1], seeds=list(range(candidates)), states=states)
        info[f"sample_s {name}"] = time.perf_counter() - start
        future = videos[:, :, 1:]  # [B, K, T-1, ...]: frame 0 is the shared observation
        reads = idm.predict(future.flatten(0, 2)).view(*future.shape[:3], -1)
        rows = [per_clip(videos[b, :, 1:], reads[b], real[b, 1:], actions[b, 1:], joint_range)
                | picks_l1(judges, videos[b], real[b, 0], prompts[b], reads[b], actions[b, 1:], decode,
                           float(cfg.data.fps), spec)
                for b in range(len(items))]
        scores[name] = {metric: np.array([row[metric] for row in rows]) for metric in rows[0]}
    first = settings[0][0]
    table = {}
    for name, values in scores.items():
        table[name] = {metric: float(v.mean()) for metric, v in values.items()}
        if name != first:
            for metric in METRICS:
                table[name][f"{metric} - {first}"] = paired(values[metric], scores[first][metric])
        for metric in [m for m in values if m.startswith(("l1_pick_", "l1_of_mean", "l1_best"))]:
            table[name][f"{metric} - l1_mean"] = paired(values[metric], values["l1_mean"])
    return table, info


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a `train` run with a video model and an IDM")
    parser.add_argument("--setting", action="append", default=[], metavar="NAME=SAMPLER:ETA",
                        help=f"a sampler setting (repeat; default: {' '.join(DEFAULT_SETTINGS)})")
    parser.add_argument("--candidates", type=int, default=4, help="K candidates per clip (seeds 0..K-1)")
    parser.add_argument("--clips", type=int, default=4, help="evenly spread clips per held-out episode")
    parser.add_argument("--steps", type=int, default=10, help="sampling steps (the recipe's policy: 10)")
    parser.add_argument("--rerankers", default="", help="comma-separated rerankers whose picks' L1 to score")
    args = parser.parse_args(argv)
    if args.candidates < 2:
        raise SystemExit("--candidates must be at least 2: the spread is between candidates")
    settings = [parse_setting(entry) for entry in (args.setting or DEFAULT_SETTINGS)]
    if len({name for name, _, _ in settings}) != len(settings):
        raise SystemExit("--setting names must differ")
    judges = tuple(filter(None, args.rerankers.split(",")))
    table, info = measure(args.run, settings, args.candidates, args.clips, args.steps, judges)
    first = settings[0][0]
    print(f"{info['clips']} held-out clips, K = {args.candidates}, {args.steps} steps; paired per clip against "
          f"{first} (95% bootstrap interval)")
    print("| setting | sampling s | spread % of range | PSNR between candidates | PSNR vs real | L1 mean | L1 best of K "
          f"| shared error % | spread - {first} | PSNR vs real - {first} | L1 best - {first} |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, sampler, eta in settings:
        row = table[name]
        cells = [f"{info[f'sample_s {name}']:.0f}", f"{row['spread_pct']:.2f}", f"{row['psnr_between']:.2f}",
                 f"{row['psnr']:.2f}", f"{row['l1_mean']:.4f}", f"{row['l1_best']:.4f}",
                 f"{row['shared_error_pct']:.0f}"]
        for metric, fmt in (("spread_pct", "{:+.2f} ({:+.2f}, {:+.2f})"), ("psnr", "{:+.2f} ({:+.2f}, {:+.2f})"),
                            ("l1_best", "{:+.4f} ({:+.4f}, {:+.4f})")):
            cells.append("-" if name == first else fmt.format(*row[f"{metric} - {first}"]))
        print(f"| {name} ({sampler}, eta {eta:g}) | " + " | ".join(cells) + " |")

    picks = ["l1_best", "l1_of_mean", *(f"l1_pick_{name}" for name in judges)]
    print("\nL1 of one action choice per clip, against a random pick's expectation (L1 mean), clip by clip (95% CI):")
    print("| setting | L1 mean | " + " | ".join(picks) + " |\n|---|---|" + "---|" * len(picks))
    for name, _, _ in settings:
        row = table[name]
        print(f"| {name} | {row['l1_mean']:.4f} | " + " | ".join(
            "{:.4f} ({:+.4f}; {:+.4f}, {:+.4f})".format(row[p], *row[f"{p} - l1_mean"]) for p in picks) + " |")


if __name__ == "__main__":
    main()
