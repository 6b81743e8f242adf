"""Issue 4's experiment: ResNet vs MIDM (the paper's Table 4), the lambda sweep, and replay success rates.

1. Train both IDMs on clean transfer-cube demonstrations only (collected on first use into ROOT/data)
   and score them on the training split, held-out clean episodes of the same task, and held-out
   `unseen_background` and `randomized` episodes (idm/metrics.json of each run).
2. Sweep MIDM's lambda (idm.mask_weight) over 1e-1, 1e-2, 1e-3, 1e-4 (3e-3 is step 1's MIDM); one
   summary of all runs: ROOT/summary/idm_summary.{csv,md,png}.
3. Run the `replay` policy with each IDM of step 1 in the simulator (expert frames in, IDM actions
   out; the IDM sees every 5th step, 10 Hz as in training, actions interpolated between) on held-out
   seeds of the clean and unseen_background splits: ROOT/replay.md.

Every step is a plain `python -m vidar ...` command line (printed before it runs), so each result can be
reproduced alone. Finished runs are reused when the script is run again with the same ROOT.
Run: python bench/idm_table4.py --root /tmp/vidar_idm_exp [--episodes 24 --steps 1000 --eval-episodes 10]
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

LAMBDAS = ("1e-1", "1e-2", "1e-3", "1e-4")
HELDOUT = {"clean": 500, "unseen_background": 600, "randomized": 2000}  # first seed of each held-out split


def vidar(*args: str) -> None:
    """Run `python -m vidar ARGS`, echoing the command; stop on failure."""
    print("$ python -m vidar " + " ".join(shlex.quote(a) for a in args), flush=True)
    subprocess.run([sys.executable, "-m", "vidar", *args], check=True)


def data_overrides(root: Path, episodes: int, heldout: int) -> list[str]:
    """Clean training demonstrations plus the three held-out splits, each collected on first use."""
    camera = "height: 120, width: 160, frame_stride: 5"
    args = [f"data.root={root}/data/train_clean", f"data.generate.episodes={episodes}", "data.val_episodes=2"]
    for split, seed in HELDOUT.items():
        args.append(f"data.idm_eval.{split}={{root: {root}/data/heldout_{split}, generate: {{kind: sim, "
                    f"task: transfer_cube, episodes: {heldout}, split: {split}, seed: {seed}, {camera}}}}}")
    return args


def train_overrides(steps: int) -> list[str]:
    # "~experiment": the base config these figures were measured on, not the embedded default's recipe
    return ["~experiment", "target=idm", f"idm.train.max_steps={steps}", f"idm.optim.warmup_steps={max(1, steps // 10)}",
            "trainer.val_check_interval=250", "trainer.enable_progress_bar=false", "callbacks=default"]


def replay(run: Path, split: str, episodes: int, out: Path) -> dict:
    """Success rate of the replay policy with the IDM of `run` on `episodes` held-out seeds of `split`."""
    results = out / "results.json"
    if not results.is_file():
        vidar("eval", "policy=replay", f"policy.run={run}", "task=transfer_cube", f"split={split}",
              f"episodes={episodes}", "policy.frame_stride=5", "video_episodes=1", "progress=false",
              f"hydra.run.dir={out}")
    return json.loads(results.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/vidar_idm_exp"))
    parser.add_argument("--episodes", type=int, default=24, help="clean training demonstrations")
    parser.add_argument("--heldout", type=int, default=4, help="episodes of each held-out split")
    parser.add_argument("--steps", type=int, default=1000, help="IDM training steps per run")
    parser.add_argument("--eval-episodes", type=int, default=10, help="simulator episodes per replay evaluation")
    args = parser.parse_args()
    root = args.root.resolve()
    common = [*train_overrides(args.steps), *data_overrides(root, args.episodes, args.heldout)]
    table4, sweep = root / "table4", root / "lambda"
    if not (table4 / "idm_summary.md").is_file():
        vidar("train", "-m", "idm=resnet,midm", *common, f"hydra.sweep.dir={table4}")
    if not (sweep / "idm_summary.md").is_file():
        vidar("train", "-m", "idm=midm", f"idm.mask_weight={','.join(LAMBDAS)}", *common, f"hydra.sweep.dir={sweep}")
    subprocess.run([sys.executable, "-m", "vidar.idm.sweep", str(table4), str(sweep), "--out", str(root / "summary")],
                   check=True)
    lines = ["| idm | split | episodes | success rate | reward stage rates |", "|---|---|---|---|---|"]
    for run in sorted(p for p in table4.iterdir() if (p / "idm" / "metrics.json").is_file()):
        name = json.loads((run / "idm" / "metrics.json").read_text())["idm"]
        for split in ("clean", "unseen_background"):
            r = replay(run, split, args.eval_episodes, root / "replay" / f"{name}_{split}")
            stages = ", ".join(f"{k}: {v:.2f}" for k, v in r["stage_rates"].items())
            lines.append(f"| {name} | {split} | {r['episodes']} | {r['success_rate']:.2f} | {stages} |")
    (root / "replay.md").write_text("\n".join(lines) + "\n")
    print((root / "summary" / "idm_summary.md").read_text())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
