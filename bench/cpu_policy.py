"""Issue 24's comparison: the recipe's policy at K = 1 and at K = 4 under each reranker, and the bc baseline, on
the same unseen seeds, with paired differences against K = 1.

Rows (transfer_cube, clean, `--episodes` seeds from `--seed` on; each one plain `python -m vidar eval ...`
command, printed before it runs, into OUT/<row>; a row whose results.json holds all `--episodes` episodes is
reused, and one with fewer is run again, which resumes its evaluation from its episodes.jsonl):
- vidar_k1: pi = I o G with one candidate (no test-time scaling);
- vidar_k4_<reranker>: four candidates ranked by each of `--rerankers` (progress, heuristic, random, ...), and
  vidar_k4_<NAME> for each `--reranker-row NAME=RERANKER [OVERRIDE ...]` (a reranker with other parameters);
- <vidar row>_replan<N>: each of those receding-horizon instead, planning again after N executed frames, for
  each N of `--replan`, <vidar row>_steps<S>, sampling with S UniPC steps, for each S of `--steps`
  (lever 5 of the issue), and <vidar row>_cfg<G>, sampling with classifier-free guidance scale G, for each G
  of `--guidance` (1: no guidance, one network pass a step instead of two), <vidar row>_smooth<W>, each
  executed action the mean of the IDM's reads of W imagined frames (policy.smooth_frames), for each W of
  `--smooth`, <vidar row>_eta<E>, sampled by stochastic Euler (`policy.sampler=euler policy.eta=E`, 10 steps;
  the candidate-diversity lever) for each E of `--eta`, and <vidar row>_idm_<NAME>, the
  frames decoded by the IDM of another run, for each `--idm-run NAME=RUN` (the IDM lever: the same video model,
  another inverse dynamics model);
- bc (or NAME): the direct visuomotor baseline of each `--bc-run [NAME=]RUN` (a `train target=bc` run).
The Vidar rows plan open loop (unless _replan<N>) with 10 UniPC steps (unless _steps<S>) at the run's
video.guidance_scale (unless _cfg<G>), as the recipe's own evaluation does. For each row the table gives success, the reward-stage rates, and the paired difference in
success and in the highest reward stage reached against vidar_k1 on the same seeds, with a 95% bootstrap
interval over the seeds (2,000 resamples): an interval that excludes 0 is a difference beyond the noise of
that many episodes. It also counts the seeds each row wins (succeeds where K = 1 fails) and loses.

Run: python bench/cpu_policy.py --run RUN --out DIR [--episodes 20] [--rerankers progress,heuristic,random]
     [--reranker-row "lowest=progress reranker.params.weights={progress:-1.0,regress:0.0,plausible:0.0}"]
     [--replan 2,4] [--steps 20] [--guidance 1,4] [--smooth 3] [--eta 1] [--idm-run r4k=IDM_RUN ...]
     [--bc-run bc10=RUN2 --bc-run bc40=RUN3 ...] [--only vidar_k4_progress_eta1]
(`--only` runs only the named rows of those the flags make, and vidar_k1.)
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

VIDAR = ["policy=vidar", "policy.sampler=unipc"]


def rows(args: argparse.Namespace) -> dict[str, list[str]]:
    """Row name -> the eval overrides that make it."""
    vidar = {"vidar_k1": [*VIDAR, f"policy.run={args.run}", "policy.candidates=1", "reranker=none"]}
    for name in filter(None, args.rerankers.split(",")):
        vidar[f"vidar_k4_{name}"] = [*VIDAR, f"policy.run={args.run}", "policy.candidates=4", f"reranker={name}"]
    for entry in args.reranker_row:
        name, _, spec = entry.partition("=")
        words = shlex.split(spec)
        if not (name and words):
            raise SystemExit(f"--reranker-row {entry!r}: give NAME=RERANKER [OVERRIDE ...], e.g. "
                             "\"lowest=progress reranker.params.weights={progress:-1.0,regress:0.0,plausible:0.0}\"")
        vidar[f"vidar_k4_{name}"] = [*VIDAR, f"policy.run={args.run}", "policy.candidates=4", f"reranker={words[0]}",
                                     *words[1:]]
    variants = {"": ["policy.mode=open_loop", "policy.steps=10"]}
    for every in filter(None, args.replan.split(",")):
        variants[f"_replan{int(every)}"] = ["policy.mode=receding_horizon", f"policy.replan_every={int(every)}",
                                            "policy.steps=10"]
    for steps in filter(None, args.steps.split(",")):
        variants[f"_steps{int(steps)}"] = ["policy.mode=open_loop", f"policy.steps={int(steps)}"]
    for scale in filter(None, args.guidance.split(",")):
        variants[f"_cfg{float(scale):g}"] = ["policy.mode=open_loop", "policy.steps=10",
                                             f"policy.guidance_scale={float(scale)}"]
    for window in filter(None, args.smooth.split(",")):
        variants[f"_smooth{int(window)}"] = ["policy.mode=open_loop", "policy.steps=10",
                                             f"policy.smooth_frames={int(window)}"]
    for eta in filter(None, args.eta.split(",")):
        variants[f"_eta{float(eta):g}"] = ["policy.mode=open_loop", "policy.steps=10", "policy.sampler=euler",
                                           f"policy.eta={float(eta)}"]
    for entry in args.idm_run:
        name, _, run = entry.partition("=")
        if not (name and run):
            raise SystemExit(f"--idm-run {entry!r}: give NAME=RUN, RUN a run whose idm/ stage decodes the frames")
        variants[f"_idm_{name}"] = ["policy.mode=open_loop", "policy.steps=10", f"policy.idm_run={run}"]
    table = {name + suffix: overridden(overrides, extra)
             for suffix, extra in variants.items() for name, overrides in vidar.items()}
    for entry in args.bc_run:
        name, _, run = entry.rpartition("=")
        table[name or "bc"] = ["policy=bc", f"policy.run={run}"]
    return table


def finished(results: Path, episodes: int) -> dict | None:
    """An evaluation's results.json when it holds all its episodes (eval rewrites it after every episode)."""
    done = json.loads(results.read_text()) if results.is_file() else None
    return done if done is not None and len(done["per_episode"]) >= episodes else None


def run_row(name: str, overrides: list[str], args: argparse.Namespace) -> dict:
    """The results of one row, evaluated (or its evaluation resumed) unless OUT/<name>/results.json is finished."""
    out = Path(args.out) / name
    results = out / "results.json"
    done = finished(results, args.episodes)
    if done is None:
        command = [sys.executable, "-m", "vidar", "eval", *overrides, "task=transfer_cube", "split=clean",
                   f"episodes={args.episodes}", f"seed={args.seed}", "video_episodes=1", "progress=false",
                   "stop_on_success=true", f"hydra.run.dir={out}"]
        print("$ " + " ".join(shlex.quote(c) for c in command[1:]), flush=True)
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        done = json.loads(results.read_text())
    return done


def only(table: dict[str, list[str]], names: str) -> dict[str, list[str]]:
    """The rows of `table` that `names` (comma-separated) lists, with vidar_k1; all of them when it lists none."""
    wanted = set(filter(None, names.split(",")))
    if not wanted:
        return table
    unknown = wanted - set(table)
    if unknown:
        raise SystemExit(f"--only {', '.join(sorted(unknown))}: not a row of these flags; they make {', '.join(table)}")
    return {name: overrides for name, overrides in table.items() if name in wanted | {"vidar_k1"}}


def overridden(base: list[str], extra: list[str]) -> list[str]:
    """`base` then `extra`, without the overrides of `base` whose key `extra` sets again (one value per key)."""
    keys = {entry.partition("=")[0] for entry in extra}
    return [entry for entry in base if entry.partition("=")[0] not in keys] + list(extra)


def paired(a: np.ndarray, b: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over the same seeds and its 95% bootstrap interval."""
    diff = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), size=(resamples, len(diff)))].mean(axis=1)
    return float(diff.mean()), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def by_seed(results: dict) -> dict[int, dict]:
    return {int(e["seed"]): e for e in results["per_episode"]}


def table(done: dict[str, dict]) -> str:
    """The markdown table, with paired differences against vidar_k1."""
    if "vidar_k1" not in done:
        raise SystemExit("no vidar_k1 row (OUT/vidar_k1/results.json), which the others are paired against: run "
                         "the comparison without --summarize, or give the --out that holds it")
    reference = by_seed(done["vidar_k1"])
    lines = ["| row | episodes | success | reward stages 1-4 | success - K=1 (95% CI) | seeds won / lost against K=1 "
             "| max stage - K=1 (95% CI) | clipped steps (arm joints) |", "|---|---|---|---|---|---|---|---|"]
    for name, results in done.items():
        episodes = by_seed(results)
        seeds = sorted(set(episodes) & set(reference))
        stages = ", ".join(f"{v:.2f}" for v in results["stage_rates"].values())
        cells = []
        for key in ("success", "max_reward"):
            if name == "vidar_k1" or not seeds:
                cells.append("-")
                continue
            mean, low, high = paired(np.array([float(episodes[s][key]) for s in seeds]),
                                     np.array([float(reference[s][key]) for s in seeds]))
            cells.append(f"{mean:+.2f} ({low:+.2f}, {high:+.2f})")
        won = sum(bool(episodes[s]["success"]) and not reference[s]["success"] for s in seeds)
        lost = sum(bool(reference[s]["success"]) and not episodes[s]["success"] for s in seeds)
        record = "-" if name == "vidar_k1" or not seeds else f"{won} / {lost}"
        lines.append(f"| {name} | {results['episodes']} | {results['success_rate']:.2f} | {stages} | {cells[0]} "
                     f"| {record} | {cells[1]} | {clipping(results['per_episode'])} |")
    return "\n".join(lines)


def clipping(episodes: list[dict]) -> str:
    """Executed steps whose action was clipped at the joint limits, of all executed; in brackets those with an arm
    joint clipped (the rest only saturate a gripper at 0 or 1, where the demonstrations hold it most of the time)."""
    keys = ("clipped_steps", "steps", "clipped_arm_steps")
    if not episodes or not all(set(keys) <= set(e) for e in episodes):
        return "-"  # results written before the arm joints were counted apart
    clipped, steps, arm = (sum(int(e[key]) for e in episodes) for key in keys)
    return f"{clipped} of {steps} ({arm})"


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="a `train experiment=cpu_policy` run")
    parser.add_argument("--out", required=True)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=100000)
    parser.add_argument("--rerankers", default="progress,heuristic,random")
    parser.add_argument("--reranker-row", action="append", default=[], metavar="NAME=RERANKER [OVERRIDE ...]",
                        help="also row vidar_k4_NAME: K = 4 with reranker=RERANKER and these eval overrides (e.g. its "
                             "reranker.params); repeat for several")
    parser.add_argument("--replan", default="", metavar="N,M",
                        help="also every Vidar row receding-horizon, planning again after N executed frames")
    parser.add_argument("--steps", default="", metavar="S,T", help="also every Vidar row with S sampling steps")
    parser.add_argument("--guidance", default="", metavar="G,H",
                        help="also every Vidar row sampled with classifier-free guidance scale G (1: none)")
    parser.add_argument("--smooth", default="", metavar="W,V",
                        help="also every Vidar row executing each action as the mean over W imagined frames")
    parser.add_argument("--eta", default="", metavar="E,F",
                        help="also every Vidar row sampled by stochastic Euler at policy.eta=E (10 steps)")
    parser.add_argument("--idm-run", action="append", default=[], metavar="NAME=RUN",
                        help="also every Vidar row with the IDM of RUN (a `train target=idm` run); repeat for several")
    parser.add_argument("--bc-run", action="append", default=[], metavar="[NAME=]RUN",
                        help="a `train target=bc` run evaluated as row NAME (default bc); repeat for several")
    parser.add_argument("--only", default="", metavar="ROW,ROW",
                        help="of the rows the other flags make, run only these (and vidar_k1, the reference)")
    parser.add_argument("--summarize", action="store_true", help="only tabulate the rows OUT already holds")
    args = parser.parse_args(argv)
    work = only(rows(args), args.only)
    if args.summarize:
        work = {n: o for n, o in work.items() if (Path(args.out) / n / "results.json").is_file()}
    done = {name: run_row(name, overrides, args) for name, overrides in work.items()}
    text = table(done)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "cpu_policy_table.md").write_text(text + "\n")
    print(text)
    return text


if __name__ == "__main__":
    main()
