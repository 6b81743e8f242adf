"""Issue 9's experiment: the full Vidar policy against its references in the simulator, row by row.

Rows (transfer_cube, `--episodes` held-out seeds from 100000 on every split):
- scripted: ACT's expert (the upper bound of the task's scenes);
- replay: the expert's own frames through each IDM (the IDM alone on perfect video);
- vidar: pi = I o G with K = 4 candidates and each of the `heuristic` and `action` rerankers; with K = 1
  (`reranker=none`, no test-time scaling); with the ResNet IDM instead of MIDM; open loop instead of
  receding horizon.
Every row is one plain `python -m vidar eval ...` command (printed before it runs) into OUT/<row>/<split>;
finished rows are reused when the script runs again with the same OUT, so an interrupted experiment
resumes. `--jobs 2` runs two rows at once, one CPU thread each. The table (markdown) is printed at the end
and written to OUT/policy_table.md.

Run: python bench/policy_table.py --video-run RUN --midm-run RUN --resnet-run RUN --out DIR [--episodes 20]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def rows(args: argparse.Namespace) -> dict[str, list[str]]:
    """Row name -> the eval overrides that make it."""
    vidar = ["policy=vidar", f"policy.run={args.video_run}", f"policy.steps={args.steps}", f"policy.sampler={args.sampler}",
             f"policy.replan_every={args.replan_every}"]
    midm, resnet = f"policy.idm_run={args.midm_run}", f"policy.idm_run={args.resnet_run}"
    return {
        "scripted": ["policy=scripted"],
        "replay_midm": ["policy=replay", f"policy.run={args.midm_run}", "policy.frame_stride=5"],
        "replay_resnet": ["policy=replay", f"policy.run={args.resnet_run}", "policy.frame_stride=5"],
        "vidar_k4_heuristic": [*vidar, midm, "policy.candidates=4", "reranker=heuristic"],
        "vidar_k4_action": [*vidar, midm, "policy.candidates=4", "reranker=action"],
        "vidar_k1": [*vidar, midm, "policy.candidates=1", "reranker=none"],
        "vidar_k4_heuristic_resnet": [*vidar, resnet, "policy.candidates=4", "reranker=heuristic"],
        "vidar_k4_heuristic_open_loop": [*vidar, midm, "policy.candidates=4", "reranker=heuristic",
                                         "policy.mode=open_loop"],
    }


def run_row(name: str, overrides: list[str], split: str, args: argparse.Namespace) -> dict:
    """The results of one row on one split, evaluated unless OUT/<name>/<split>/results.json exists."""
    out = Path(args.out) / name / split
    results = out / "results.json"
    if not results.is_file():
        command = [sys.executable, "-m", "vidar", "eval", *overrides, "task=transfer_cube", f"split={split}",
                   f"episodes={args.episodes}", "video_episodes=2", "progress=false", "stop_on_success=true",
                   f"hydra.run.dir={out}"]
        print("$ " + " ".join(shlex.quote(c) for c in command[1:]), flush=True)
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
        subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return json.loads(results.read_text())


def summary_row(name: str, split: str, results: dict) -> str:
    """One markdown row: success, reward stages, and for vidar rows the planning time and chosen indices."""
    stages = ", ".join(f"{v:.2f}" for v in results["stage_rates"].values())
    chunks = [c for e in results["per_episode"] for c in (e.get("policy") or {}).get("chunks", [])]
    plan = f"{sum(c['total_s'] for c in chunks) / len(chunks):.2f}" if chunks else "-"
    chosen = [c["chosen"] for c in chunks]
    spread = "-" if not chunks else " / ".join(str(chosen.count(k)) for k in range(max(chosen) + 1))
    return (f"| {name} | {split} | {results['episodes']} | {results['success_rate']:.2f} | {stages} | {len(chunks) or '-'} "
            f"| {plan} | {spread} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--video-run", required=True)
    parser.add_argument("--midm-run", required=True)
    parser.add_argument("--resnet-run", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--splits", default="clean,unseen_background")
    parser.add_argument("--rows", default=None, help="comma-separated row names (default: all)")
    parser.add_argument("--steps", type=int, default=10, help="sampling steps per plan")
    parser.add_argument("--sampler", default="unipc")
    parser.add_argument("--replan-every", type=int, default=8, help="receding horizon: frames executed per plan")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1, help="CPU threads per eval process")
    parser.add_argument("--summarize", action="store_true", help="only tabulate the rows OUT already holds")
    args = parser.parse_args()
    table = rows(args)
    chosen = args.rows.split(",") if args.rows else list(table)
    unknown = sorted(set(chosen) - set(table))
    if unknown:
        parser.error(f"unknown rows {unknown}; choose from {', '.join(table)}")
    work = [(name, split) for name in chosen for split in args.splits.split(",")]
    if args.summarize:
        work = [(n, s) for n, s in work if (Path(args.out) / n / s / "results.json").is_file()]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        done = dict(zip(work, pool.map(lambda item: run_row(item[0], table[item[0]], item[1], args), work)))
    lines = ["| row | split | episodes | success | reward stages 1-4 | plans | s per plan | chosen index counts |",
             "|---|---|---|---|---|---|---|---|", *(summary_row(n, s, done[(n, s)]) for n, s in work)]
    text = "\n".join(lines)
    if not args.summarize:
        (Path(args.out) / "policy_table.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
