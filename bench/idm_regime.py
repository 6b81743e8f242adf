"""Issue 13, part 1: the IDM in the paper's regime, one `experiment=idm_table4*` command per row.

Runs (in this order, cheapest and most telling first; each in ROOT/runs/<name>, resumable: run the script
again with the same ROOT and finished runs are skipped, an interrupted one resumes from its checkpoint):

  resnet_72x64, midm_72x64 (lambda 3e-3)            Table 4 at the default aggregated 72x64 frame
  resnet_bg_72x64, midm_bg_72x64                    trained on clean + randomized backgrounds
  midm_72x64_l{1e-1,1e-2,1e-3,1e-4}                 the lambda table
  resnet_180x160, midm_180x160                      the simulator's full aggregated frame

Each trains until idm/train_accuracy (8 training episodes, unaugmented) reaches 95% or 30,000 steps,
then scores every split (idm/metrics.json). After each run the summary ROOT/idm_summary.{csv,md,png} is
rewritten from every finished run (`python -m vidar.idm.sweep`), and ROOT/progress.md lists each run's
state: steps done, the last validation's accuracies, wall time so far.

Replay success (the IDM on the expert's own frames in the simulator, issue 13's last row): --replay
names finished runs, each is evaluated as a `replay` policy on --replay-episodes held-out seeds of every
split (ROOT/replay/<run>_<split>, one printed `python -m vidar eval` each), table in ROOT/replay.md:

  python bench/idm_regime.py --root /work/exp/idm_regime --only none --replay resnet_72x64,midm_72x64

Every validation of one run so far (accuracy, L1 and mask coverage per split, as in docs/results/idm.md):

  python bench/idm_regime.py --root /work/exp/idm_regime --history resnet_72x64

Run: python bench/idm_regime.py --root /work/exp/idm_regime [--only resnet_72x64,midm_72x64] [--steps N]
     [--set trainer=gpu --set ...]   (Hydra overrides added to every run's command, e.g. to train on a GPU)
"""

from __future__ import annotations

import argparse
import csv
import shlex
import subprocess
import sys
import time
from pathlib import Path

from idm_table4 import replay

SPLITS = ("clean", "unseen_background", "randomized")
RUNS: dict[str, list[str]] = {
    "resnet_72x64": ["experiment=idm_table4", "idm=resnet"],
    "midm_72x64": ["experiment=idm_table4", "idm=midm", "idm.mask_weight=3e-3"],
    "resnet_bg_72x64": ["experiment=idm_table4_backgrounds", "idm=resnet"],
    "midm_bg_72x64": ["experiment=idm_table4_backgrounds", "idm=midm", "idm.mask_weight=3e-3"],
    **{f"midm_72x64_l{lam}": ["experiment=idm_table4", "idm=midm", f"idm.mask_weight={lam}"]
       for lam in ("1e-1", "1e-2", "1e-3", "1e-4")},
    "resnet_180x160": ["experiment=idm_table4", "idm=resnet", "data.height=180", "data.width=160"],
    "midm_180x160": ["experiment=idm_table4", "idm=midm", "idm.mask_weight=3e-3", "data.height=180", "data.width=160"],
}


def validations(run: Path) -> list[dict[str, str]]:
    """Every logged validation of the run (rows holding idm/train_accuracy), by step; a step logged again
    after a resume keeps its latest row."""
    rows: dict[int, dict[str, str]] = {}
    for path in sorted((run / "idm").glob("version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1])):
        with path.open() as handle:
            rows.update({int(r["step"]): r for r in csv.DictReader(handle) if r.get("idm/train_accuracy")})
    return [rows[step] for step in sorted(rows)]


def last_validation(run: Path) -> dict[str, str]:
    """The last validation of the run (empty if none yet)."""
    rows = validations(run)
    return rows[-1] if rows else {}


def steps_done(row: dict[str, str]) -> str:
    """Training steps done at a logged validation (Lightning logs it at the last step's 0-based index)."""
    return str(int(row["step"]) + 1) if row.get("step") else "-"


def cell(row: dict[str, str], key: str, percent: bool = True) -> str:
    """One logged figure for a table: a percentage (or a 4-decimal number), "-" if not logged."""
    if not row.get(key):
        return "-"
    return f"{100 * float(row[key]):.1f}%" if percent else f"{float(row[key]):.4f}"


def history(run: Path) -> str:
    """A markdown table of every validation of one run: accuracy and L1 per split, mask coverage if masked."""
    rows = validations(run)
    if not rows:
        return f"{run}: no validation logged yet\n"
    splits = ("train", "val", *SPLITS)
    masked = any(rows[0].get(f"idm/{s}_mask_coverage") for s in splits)
    head = [f"{s} acc." for s in splits] + [f"{s} L1" for s in splits]
    head += [f"{s} mask" for s in splits] if masked else []
    lines = ["| step | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for r in rows:
        cells = [cell(r, f"idm/{s}_accuracy") for s in splits] + [cell(r, f"idm/{s}_l1", percent=False) for s in splits]
        cells += [cell(r, f"idm/{s}_mask_coverage") for s in splits] if masked else []
        lines.append(f"| {steps_done(r)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def progress(root: Path, seconds: dict[str, float]) -> str:
    """A markdown table of every run's state."""
    lines = ["| run | state | step | acc. train (8 ep.) | acc. val | acc. clean | acc. unseen_background | "
             "acc. randomized | wall time this session (min) |", "|---|---|---|---|---|---|---|---|---|"]
    for name in RUNS:
        run = root / "runs" / name
        state = "done" if (run / "idm" / "metrics.json").is_file() else ("started" if run.exists() else "not started")
        row = last_validation(run)
        accuracies = " | ".join(cell(row, f"idm/{s}_accuracy") for s in ("train", "val", *SPLITS))
        lines.append(f"| {name} | {state} | {steps_done(row)} | {accuracies} | "
                     f"{seconds.get(name, 0) / 60:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/work/exp/idm_regime"))
    parser.add_argument("--only", help="comma-separated run names (default: all, in order)")
    parser.add_argument("--steps", type=int, help="override the 30,000-step ceiling")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a Hydra override added to every run's command (repeatable), e.g. trainer=gpu")
    parser.add_argument("--replay", help="comma-separated finished runs to evaluate as replay policies")
    parser.add_argument("--replay-episodes", type=int, default=20, help="simulator episodes per run and split")
    parser.add_argument("--history", help="print every validation of this run (finished or not) and exit")
    args = parser.parse_args()
    root = args.root.resolve()
    if args.history:
        if args.history not in RUNS:
            sys.exit(f"unknown run {args.history!r}; choose from {', '.join(RUNS)}")
        print(history(root / "runs" / args.history), end="")
        return
    names = [] if args.only == "none" else args.only.split(",") if args.only else list(RUNS)
    replays = args.replay.split(",") if args.replay else []
    unknown = sorted(set(names + replays) - set(RUNS))
    if unknown:
        sys.exit(f"unknown runs {unknown}; choose from {', '.join(RUNS)} (or --only none)")
    seconds: dict[str, float] = {}
    for name in names:
        run = root / "runs" / name
        if (run / "idm" / "metrics.json").is_file():
            continue
        command = [sys.executable, "-m", "vidar", "train", *RUNS[name], f"hydra.run.dir={run}", f"data.cache={root}/data"]
        if args.steps:
            command.append(f"idm.train.max_steps={args.steps}")
        command += args.set
        print("$ " + " ".join(shlex.quote(c) for c in command), flush=True)
        start = time.perf_counter()
        done = subprocess.run(command)
        seconds[name] = time.perf_counter() - start
        (root / "progress.md").write_text(progress(root, seconds))
        if done.returncode != 0:
            sys.exit(f"{name} failed (exit {done.returncode}); rerun to resume it")
        finished = [str(root / "runs" / n) for n in RUNS if (root / "runs" / n / "idm" / "metrics.json").is_file()]
        subprocess.run([sys.executable, "-m", "vidar.idm.sweep", *finished, "--out", str(root)], check=True)
    (root / "progress.md").write_text(progress(root, seconds))
    print((root / "progress.md").read_text())
    if replays:
        print(replay_table(root, replays, args.replay_episodes))


def replay_table(root: Path, names: list[str], episodes: int) -> str:
    """Replay success of each finished run on every split; written to ROOT/replay.md."""
    lines = ["| run | split | episodes | success rate | reward stages 1-4 |", "|---|---|---|---|---|"]
    for name in names:
        run = root / "runs" / name
        if not (run / "idm" / "metrics.json").is_file():
            sys.exit(f"{name} has not finished training (no {run}/idm/metrics.json); train it first")
        for split in SPLITS:
            r = replay(run, split, episodes, root / "replay" / f"{name}_{split}")
            stages = ", ".join(f"{v:.2f}" for _, v in sorted(r["stage_rates"].items()))
            lines.append(f"| {name} | {split} | {r['episodes']} | {r['success_rate']:.2f} | {stages} |")
            (root / "replay.md").write_text("\n".join(lines) + "\n")
    return (root / "replay.md").read_text()


if __name__ == "__main__":
    main()
