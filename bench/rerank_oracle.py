"""How much a perfect reranker could gain, and how close each reranker comes: the Vidar policy at K candidates,
every candidate's chunk executed from the same simulator state before one is kept.

At every plan the policy imagines K futures (open loop, as bench/cpu_policy.py's rows) and decodes each into its
actions; `vidar.sim.branching.try_branches` executes each candidate's chunk from the current state and goes
back. A branch's outcome is, in order: the highest reward stage the episode has reached once it has run, the
reward stage at its end, and the progress the run's progress model reads on the cameras at its end (the real
frames, not the imagined ones). The oracle keeps the branch with the best outcome (a tie goes to the lowest
index, the rerankers' rule) and the episode goes on from it. Every reranker of `--rerankers` scores the same
candidates at the same plan, so on the oracle's path each is judged against the outcome its pick would have had:

- `best stage`: on the plans whose branches reach different stages, how often the pick reaches the best one
  (a random pick: the mean share of the branches that do);
- `top progress`: how often the pick is the branch with the highest end progress (a random pick: 1/K);
- `rank corr.`: the mean Spearman correlation of its scores with the branches' end progress over the plans
  (0 for a random pick), and `regret`: the mean progress the oracle's branch ends on above the pick's.

The oracle row's episodes (OUT/episodes.jsonl, one line per episode as it ends; a rerun resumes) and its
results.json are those of `python -m vidar eval` (success, reward stages), so `--against NAME=EVAL_DIR` pairs it
with other rows on the same seeds, as bench/cpu_policy.py does.

Run: python bench/rerank_oracle.py --run RUN --out DIR [--episodes 40] [--candidates 4] [--sampler euler --eta 1]
     [--rerankers progress,consensus,action,heuristic] [--against k1=OUT/vidar_k1 ...] [--progress-model FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from cpu_policy import by_seed, paired  # noqa: E402

TASK, SPLIT = "transfer_cube", "clean"


def outcome_keys(branches: list, progress: list[float]) -> list[tuple[int, int, float]]:
    """Each branch's outcome, best first when sorted descending: episode's best stage, end stage, end progress."""
    return [(b.episode_best, b.reward, round(float(p), 6)) for b, p in zip(branches, progress)]


def oracle_pick(keys: list[tuple]) -> int:
    """The branch with the best outcome; a tie goes to the lowest index."""
    return max(range(len(keys)), key=lambda k: (keys[k], -k))


def ranks(values: np.ndarray) -> np.ndarray:
    """Ranks (0 = lowest) with ties given their mean rank."""
    values = np.asarray(values, dtype=float)
    order = values.argsort(kind="stable")
    out = np.empty(len(values))
    out[order] = np.arange(len(values))
    for v in np.unique(values):
        tied = values == v
        out[tied] = out[tied].mean()
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation; None when either side is constant."""
    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def pick_stats(plans: list[dict[str, Any]], picker: str) -> dict[str, Any]:
    """How the picks of `picker` (a reranker's name, or `oracle`, `first`, `random` for the expected uniform
    pick) compare with each plan's branch outcomes."""
    stage_hits, stage_plans, top, corr, regret = [], 0, [], [], []
    for plan in plans:
        stages = np.array([o[0] for o in plan["outcomes"]], dtype=float)
        progress = np.array([o[2] for o in plan["outcomes"]], dtype=float)
        best_progress = progress[plan["oracle"]]
        if picker == "random":
            share = np.full(len(stages), 1.0 / len(stages))
        else:
            pick = plan["oracle"] if picker == "oracle" else 0 if picker == "first" else plan["picks"][picker]
            share = np.eye(len(stages))[pick]
        if stages.max() > stages.min():
            stage_plans += 1
            stage_hits.append(float(share[stages == stages.max()].sum()))
        top.append(float(share[int(progress.argmax())]))
        regret.append(float(best_progress - (share * progress).sum()))
        if picker not in ("oracle", "first", "random"):
            value = spearman(np.array(plan["scores"][picker]), progress)
            if value is not None:
                corr.append(value)
    return {"plans": len(plans), "stage_plans": stage_plans,
            "best_stage": float(np.mean(stage_hits)) if stage_hits else None,
            "top_progress": float(np.mean(top)) if top else None,
            "rank_corr": float(np.mean(corr)) if corr else (0.0 if picker == "random" else None),
            "regret": float(np.mean(regret)) if regret else None}


def build(args: argparse.Namespace):
    """The Vidar policy (its own pick is not used: the oracle's is), the rerankers to judge, the progress model."""
    from vidar import builders
    from vidar.paths import config_dir
    from vidar.policies import build_policy
    from vidar.progress import load_progress_model

    node = OmegaConf.load(config_dir() / "policy" / "vidar.yaml")
    node.reranker = OmegaConf.load(config_dir() / "reranker" / "random.yaml")
    node.run, node.candidates, node.mode = str(args.run), int(args.candidates), "open_loop"
    node.sampler, node.steps, node.eta = args.sampler, args.steps, float(args.eta)
    policy = build_policy(node)
    rerankers = {name: builders.build_test_time_reranker(OmegaConf.load(config_dir() / "reranker" / f"{name}.yaml"),
                                                         str(args.run))
                 for name in filter(None, args.rerankers.split(","))}
    model = Path(args.progress_model or Path(args.run) / "progress" / "weights.safetensors")
    return policy, rerankers, load_progress_model(model)


class OracleChoice:
    """The Vidar policy with the oracle's pick: `act` executes every candidate's chunk in `env` (and goes back),
    keeps the best branch, and records the plan's branch outcomes and each reranker's scores and pick."""

    def __init__(self, policy, env, rerankers: dict, progress_model):
        from vidar.data.clips import clip_frame_times

        self.policy, self.env, self.rerankers, self.progress_model = policy, env, rerankers, progress_model
        self.times = clip_frame_times(policy.num_frames, policy.fps)
        self.plans: list[dict[str, Any]] = []

    def reset(self, context) -> None:
        self.plans = []
        self.policy.reset(context)

    @torch.no_grad()
    def act(self, observation, instruction: str) -> np.ndarray:
        from vidar.policies.frames import to_control_rate
        from vidar.rerank.base import Candidates, checked_ranking
        from vidar.sim.branching import try_branches

        policy = self.policy
        plan = policy.plan(observation.images, instruction, observation.qpos)
        candidates = Candidates(plan.videos, policy.observe(observation.images), instruction, policy.fps,
                                policy.spec, decode=policy.decoder)
        full = [to_control_rate(a.numpy(), self.times, policy.spec.control_hz) for a in candidates.actions()]
        branches = try_branches(self.env, [a[: policy.execute_steps] for a in full], render_end=True)
        ends = torch.stack([policy.observe(b.images) for b in branches])
        keys = outcome_keys(branches, self.progress_model(ends).tolist())
        scores = {name: [round(float(s), 6) for s in checked_ranking(r, candidates).scores]
                  for name, r in self.rerankers.items()}
        chosen = oracle_pick(keys)
        self.plans.append({"step": self.env.steps, "outcomes": keys, "oracle": chosen, "scores": scores,
                           "picks": {name: int(np.argmax(s)) for name, s in scores.items()}})
        plan.chosen, plan.actions = chosen, full[chosen]
        return policy.record(plan)


ROW = ("seed", "max_reward", "success", "steps", "clipped_steps", "clipped_arm_steps", "wall_time_s")


def run_episode(env, oracle: OracleChoice, seed: int, max_steps: int) -> dict[str, Any]:
    """One episode on the oracle's path, rolled out as `vidar eval` rolls out (stopping at success), with every
    plan's branch outcomes and each reranker's scores and pick."""
    from vidar.protocol import EpisodeContext
    from vidar.sim.env import TASKS
    from vidar.sim.evaluate import run_episode as rollout

    instruction = TASKS[TASK]
    row = rollout(env, oracle, EpisodeContext(TASK, seed, SPLIT, instruction), instruction, max_steps,
                  stop_on_success=True)
    return {**{key: row[key] for key in ROW}, "plans": oracle.plans}


def evaluate(args: argparse.Namespace) -> tuple[dict, list[dict]]:
    """The oracle row, resumed from OUT/episodes.jsonl; results.json beside it as `vidar eval` writes it."""
    from vidar import rendering
    from vidar.atomic import write_json
    from vidar.sim.env import TASKS, AlohaSim
    from vidar.sim.evaluate import EPISODES, append_journal, read_journal, summarise

    out = Path(args.out)
    settings = {"policy": f"vidar_k{args.candidates}_oracle", "task": TASK, "split": SPLIT,
                "instruction": TASKS[TASK], "max_steps": int(args.max_steps),
                "camera": [rendering.HEIGHT, rendering.WIDTH], "run": str(args.run),
                "rerankers": args.rerankers, "sampler": args.sampler, "steps": args.steps}
    if args.eta:  # a journal of the ODE sampler (written before eta existed) resumes as it was
        settings["eta"] = float(args.eta)
    journal = out / EPISODES
    finished = read_journal(journal, settings)
    seeds = [args.seed + k for k in range(args.episodes)]
    todo = [s for s in seeds if s not in finished]
    start = time.perf_counter()
    if todo:
        policy, rerankers, progress_model = build(args)
        env = AlohaSim(TASK, split=SPLIT, max_steps=args.max_steps)
        oracle = OracleChoice(policy, env, rerankers, progress_model)
        try:
            for seed in todo:
                row = run_episode(env, oracle, seed, args.max_steps)
                append_journal(journal, {"settings": settings, **row})
                finished[seed] = row
                print(f"seed {seed}: stage {row['max_reward']}, {len(row['plans'])} plans, "
                      f"{row['wall_time_s']:.0f} s", flush=True)
        finally:
            env.close()
    rows = [finished[s] for s in seeds]
    results = summarise([{k: v for k, v in r.items() if k != "plans"} for r in rows], [], seeds, settings, start,
                        len(seeds) - len(todo))
    write_json(out / "results.json", results)
    return results, rows


def report(results: dict, rows: list[dict], rerankers: list[str], against: list[str]) -> str:
    """The oracle row against other rows on the same seeds, and every picker against the branch outcomes."""
    episodes = by_seed(results)
    stages = ", ".join(f"{v:.2f}" for v in results["stage_rates"].values())
    lines = [f"oracle: success {sum(r['success'] for r in rows)} of {len(rows)}, reward stages {stages}", "",
             "| row | success | oracle - row, success (95% CI) | oracle - row, max stage (95% CI) |", "|---|---|---|---|"]
    for entry in against:
        name, _, folder = entry.partition("=")
        other = by_seed(json.loads((Path(folder) / "results.json").read_text()))
        seeds = sorted(set(episodes) & set(other))
        cells = []
        for key in ("success", "max_reward"):
            mean, low, high = paired(np.array([float(episodes[s][key]) for s in seeds]),
                                     np.array([float(other[s][key]) for s in seeds]))
            cells.append(f"{mean:+.2f} ({low:+.2f}, {high:+.2f})")
        lines.append(f"| {name} | {sum(bool(other[s]['success']) for s in seeds)} of {len(seeds)} | {cells[0]} "
                     f"| {cells[1]} |")
    plans = [p for r in rows for p in r["plans"]]
    spread = [max(o[2] for o in p["outcomes"]) - min(o[2] for o in p["outcomes"]) for p in plans]
    differ = sum(len({o[0] for o in p["outcomes"]}) > 1 for p in plans)
    lines += ["", f"{len(plans)} plans; the branches reach different stages in {differ}; the end progress spans "
              f"{np.mean(spread):.3f} on average (median {np.median(spread):.3f}, largest {max(spread):.3f})", "",
              "| pick | best stage (of the plans that differ) | top progress | rank corr. | regret |", "|---|---|---|---|---|"]

    def cell(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    for picker in ["oracle", "first", "random", *rerankers]:
        stats = pick_stats(plans, picker)
        lines.append(f"| {picker} | {cell(stats['best_stage'])} | {cell(stats['top_progress'])} "
                     f"| {cell(stats['rank_corr'])} | {stats['regret']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="a `train` run with a video model, IDM and progress model")
    parser.add_argument("--out", required=True, help="the oracle row's folder (episodes.jsonl, results.json)")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--candidates", type=int, default=4)
    parser.add_argument("--rerankers", default="progress,consensus,action,heuristic")
    parser.add_argument("--sampler", default="unipc")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--eta", type=float, default=0.0,
                        help="stochastic sampling (policy.eta; needs --sampler euler)")
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--progress-model", default=None, help="default: RUN/progress/weights.safetensors")
    parser.add_argument("--against", action="append", default=[], help="NAME=EVAL_DIR, a row to pair with")
    args = parser.parse_args(argv)
    # every branch starts from the same counters, so the simulator's first-clipping warning would repeat K times
    logging.getLogger("vidar.sim.env").setLevel(logging.ERROR)
    results, rows = evaluate(args)
    text = report(results, rows, [n for n in args.rerankers.split(",") if n], args.against)
    (Path(args.out) / "report.md").write_text(text + "\n")
    print(text)
    return text


if __name__ == "__main__":
    main()
