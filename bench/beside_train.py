"""The IDM beside the video stages (`idm_beside_video=true`) against the stages in order: the same short
`experiment=cpu_policy` run, from an empty run folder each time, timed end to end.

Both runs train the autoencoder, the IDM, the progress model and the video model for the steps given, without
the simulator evaluation (`callbacks.aloha_eval=null`), on the recipe's demonstrations, which are collected into
the cache first (not timed). In order, the stages take every thread one after the other; beside, the IDM trains in
a second process on half of the threads while the progress and video stages train on the other half, and the
one left takes all threads when the other ends. The rounds alternate the order of the two runs. The figure is
the wall clock of each (and the CPU time its processes used), and in order / beside.

Run: MUJOCO_GL=egl python bench/beside_train.py --out DIR [--idm-steps 300 --video-steps 300 --rounds 1 --beside-first]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path

MODES = {"in order": "false", "beside": "true"}


def overrides(args: argparse.Namespace) -> list[str]:
    """The recipe, shortened to the steps given and without its simulator evaluation."""
    return ["experiment=cpu_policy", "callbacks.aloha_eval=null", f"idm.train.max_steps={args.idm_steps}",
            f"idm.optim.warmup_steps={min(400, args.idm_steps // 4)}", "idm.train.codec_round_trip.precompute=true",
            f"stage.finetune.max_steps={args.video_steps}", f"backbone.autoencoder.max_steps={args.autoencoder_steps}",
            f"reranker.train.max_steps={args.progress_steps}"]


def collect_first(args: argparse.Namespace) -> None:
    """The recipe's demonstrations in the cache, collected as `train` would (outside the timed runs)."""
    from hydra import compose, initialize_config_dir

    from vidar.data.sources import target_embodiment
    from vidar.paths import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("train", overrides=overrides(args))
    target_embodiment(cfg.data)


def timed_run(args: argparse.Namespace, mode: str, folder: Path) -> dict[str, float]:
    """One `python -m vidar train` in `folder`: its wall clock and its processes' CPU time (s)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    command = [sys.executable, "-m", "vidar", "train", *overrides(args), f"idm_beside_video={MODES[mode]}",
               f"hydra.run.dir={folder}"]
    with open(folder.parent / f"{folder.name}.log", "w") as log:
        subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"wall": wall, "cpu": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="a folder for the run folders and their logs")
    parser.add_argument("--idm-steps", type=int, default=300)
    parser.add_argument("--video-steps", type=int, default=300)
    parser.add_argument("--autoencoder-steps", type=int, default=100)
    parser.add_argument("--progress-steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--beside-first", action="store_true", help="start with the run beside (then alternate)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    collect_first(args)
    results: dict[str, list[dict[str, float]]] = {mode: [] for mode in MODES}
    for r in range(args.rounds):
        order = list(MODES) if (r + args.beside_first) % 2 == 0 else list(MODES)[::-1]
        for mode in order:
            folder = args.out / f"{mode.replace(' ', '_')}_{r}"
            if folder.exists():
                raise SystemExit(f"{folder} exists: give another --out (the runs must start from empty folders)")
            results[mode].append(timed_run(args, mode, folder))
            print(f"round {r}: {mode}: {results[mode][-1]['wall']:.0f} s wall, {results[mode][-1]['cpu']:.0f} s CPU",
                  flush=True)
    print(f"\nIDM {args.idm_steps} steps, video {args.video_steps}, autoencoder {args.autoencoder_steps}, progress "
          f"{args.progress_steps}; {args.rounds} round(s)")
    print("| run | wall (min) | CPU (min) |\n|---|---|---|")
    for mode, rows in results.items():
        wall, cpu = (sum(row[k] for row in rows) / len(rows) / 60 for k in ("wall", "cpu"))
        print(f"| {mode} | {wall:.1f} | {cpu:.1f} |")
    ratios = [a["wall"] / b["wall"] for a, b in zip(results["in order"], results["beside"])]
    print(f"in order / beside, wall: {', '.join(f'{x:.2f}' for x in ratios)}")


if __name__ == "__main__":
    main()
