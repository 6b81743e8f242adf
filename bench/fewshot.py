"""Issue 13, part 2: embodied pre-training vs none, fine-tuning on N = 4, 8 and 16 target demonstrations.

Each row is one `python -m vidar train experiment=fewshot ...` command (printed before it runs), in
ROOT/runs/n<N>_<none|pretrained>; rerunning the script with the same ROOT skips finished runs and
resumes an interrupted one. The held-out target episodes (seeds 16-19) are the same for every N.
Pre-training does not see the target (stage pretrain trains on data.mixture only), so it is run once:
a pre-trained row starts from a copy of a finished video/pretrain folder of another pre-trained row
when there is one (its weights and stage.json; PRETRAINING_SOURCE names where it came from), else it
pre-trains itself. --rows runs some rows only (e.g. two lanes side by side on two cores). For each N of
--control (default 4) one more row fine-tunes without pre-training for the pre-trained row's total
steps (3,000), continuing from the 1,000-step row's last checkpoint: more steps, or the other data?

The table ROOT/fewshot.md has, per run, the fine-tuning stage's last held-out flow loss (val/loss), the
imagined frames' error against the expert's real future frames (val/imagined_psnr, val/imagined_l1) and
the Vidar policy's simulator success rate and reward stages (--episodes episodes, decoded by the IDM of
--idm-run), and under it the reference of holding the conditioning frame still.

Run: python bench/fewshot.py --root /work/exp/fewshot --idm-run /work/exp/idm_regime/runs/midm_72x64
"""

from __future__ import annotations

import argparse
import csv
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

HELD_OUT = [16, 17, 18, 19]


def last_logged(run: Path, key: str) -> str:
    """The last value of `key` in the fine-tuning stage's metrics.csv, formatted (- when none yet)."""
    values = []
    for path in sorted((run / "video" / "finetune").glob("version_*/metrics.csv")):
        with path.open() as handle:
            values += [row[key] for row in csv.DictReader(handle) if row.get(key)]
    return f"{float(values[-1]):.4g}" if values else "-"


def success(run: Path) -> tuple[str, str]:
    """The fine-tuned policy's success rate (with its episode count) and reward-stage rates, from eval/."""
    latest = sorted((run / "video" / "finetune").glob("eval/step_*/results.json"))
    if not latest:
        return "-", "-"
    results = json.loads(latest[-1].read_text())
    stages = ", ".join(f"{v:.2f}" for _, v in sorted(results["stage_rates"].items()))
    return f"{results['success_rate']:.2f} ({results['episodes']} ep.)", stages


def finished_pretraining(root: Path) -> Path | None:
    """A pre-trained row's own finished video/pretrain folder (not a copy), if any."""
    for folder in sorted(root.glob("runs/*_pretrained/video/pretrain")):
        if (folder / "weights.safetensors").is_file() and not (folder / "PRETRAINING_SOURCE").exists():
            return folder
    return None


def share_pretraining(source: Path | None, run: Path) -> None:
    """Start `run` from `source`'s finished pre-training stage (the same mixture, seed and steps), unless
    `run` already has a pre-training stage of its own (finished, copied or in progress)."""
    target = run / "video" / "pretrain"
    if source is None or target.exists():
        return
    partial = target.with_name("pretrain.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    for name in ("stage.json", "weights.safetensors"):
        shutil.copy2(source / name, partial / name)
    (partial / "PRETRAINING_SOURCE").write_text(f"{source}\n")
    partial.rename(target)  # complete or absent: a half copy is never taken for a finished stage


def hold_first_frame(run: Path) -> str:
    """The reference a video model must beat: the conditioning frame held still, scored like the imagined
    frames (the first val_samples held-out clips of the first validation batch, and all held-out clips)."""
    import torch
    from omegaconf import OmegaConf

    from vidar.data.sources import target_source
    from vidar.stages.video import video_datamodule
    from vidar.training.settings import TrainSettings
    from vidar.video.metrics import imagined_frame_error

    cfg = OmegaConf.load(run / "config.yaml")
    datamodule = video_datamodule([target_source(cfg.data)], TrainSettings.from_config(cfg))
    datamodule.setup("fit")
    batches = [b["video"] for b in datamodule.val_dataloader()]
    clips = torch.cat(batches)

    def held(real: torch.Tensor) -> tuple[float, float]:
        error = imagined_frame_error(real, real[:, :1].expand_as(real))
        return sum(error["psnr"]) / len(error["psnr"]), sum(error["l1"]) / len(error["l1"])

    first = held(batches[0][: cfg.video.val_samples])
    every = held(clips)
    return (f"Holding the conditioning frame still: PSNR {first[0]:.2f} dB, L1 {first[1]:.4f} on the "
            f"{min(cfg.video.val_samples, len(batches[0]))} clips the rows are scored on; {every[0]:.2f} dB, "
            f"{every[1]:.4f} on all {len(clips)} held-out clips.")


PRETRAIN_STEPS, FINETUNE_STEPS = 2000, 1000
KINDS = {  # row kind: (overrides, the table's pre-training cell)
    "none": (["stage=[finetune]"], "no"),
    "pretrained": ([f"stage.pretrain.max_steps={PRETRAIN_STEPS}"], "yes"),
    "longer": (["stage=[finetune]", f"stage.finetune.max_steps={PRETRAIN_STEPS + FINETUNE_STEPS}"],
               f"no, {PRETRAIN_STEPS + FINETUNE_STEPS:,} fine-tuning steps (the pre-trained row's total)"),
}


def row_name(n: int, kind: str) -> str:
    return f"n{n}_none_{PRETRAIN_STEPS + FINETUNE_STEPS}steps" if kind == "longer" else f"n{n}_{kind}"


def continue_from(source: Path, run: Path) -> None:
    """Start a longer run without pre-training from the checkpoint its shorter twin ended at (the same
    command's first steps), unless it has a fine-tuning stage of its own."""
    checkpoint = source / "video" / "finetune" / "checkpoints" / "last.ckpt"
    target = run / "video" / "finetune" / "checkpoints" / "last.ckpt"
    if checkpoint.is_file() and not target.parent.parent.exists():
        target.parent.mkdir(parents=True)
        shutil.copy2(checkpoint, target.with_suffix(".partial"))
        target.with_suffix(".partial").rename(target)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/work/exp/fewshot"))
    parser.add_argument("--idm-run", type=Path, required=True, help="a trained IDM run: the policy's decoder")
    parser.add_argument("--n", default="4,8,16", help="target demonstrations per run")
    parser.add_argument("--episodes", type=int, default=10, help="simulator episodes of the policy per run")
    parser.add_argument("--rows", help="comma-separated row names to run (n4_none, n4_pretrained, ...); default all")
    parser.add_argument("--control", default="4", help="N values that also get a row without pre-training "
                        "fine-tuned for the pre-trained row's total steps (more steps, or the other data?)")
    args = parser.parse_args()
    root = args.root.resolve()
    control = {int(x) for x in args.control.split(",") if x}
    rows = ["| N | pre-training | val/loss | val/imagined_psnr (dB) | val/imagined_l1 | success rate | "
            "reward stages 1-4 |", "|---|---|---|---|---|---|---|"]
    for n in (int(x) for x in args.n.split(",")):
        episodes = ",".join(str(i) for i in [*range(n), *HELD_OUT])
        for kind in ("none", "pretrained", *(["longer"] if n in control else [])):
            name = row_name(n, kind)
            run = root / "runs" / name
            overrides, label = KINDS[kind]
            command = [sys.executable, "-m", "vidar", "train", "experiment=fewshot", f"data.episodes=[{episodes}]",
                       f"data.cache={root}/data", f"callbacks.aloha_eval.idm_run={args.idm_run.resolve()}",
                       f"callbacks.aloha_eval.episodes={args.episodes}", f"hydra.run.dir={run}", *overrides]
            chosen = args.rows is None or name in args.rows.split(",")
            if chosen and not (run / "train_summary.json").is_file():
                if kind == "pretrained":
                    share_pretraining(finished_pretraining(root), run)
                if kind == "longer":
                    continue_from(root / "runs" / row_name(n, "none"), run)
                print("$ " + " ".join(shlex.quote(c) for c in command), flush=True)
                subprocess.run(command, check=True)
            rate, stages = success(run)
            rows.append(f"| {n} | {label} | {last_logged(run, 'val/loss')} | "
                        f"{last_logged(run, 'val/imagined_psnr')} | {last_logged(run, 'val/imagined_l1')} | "
                        f"{rate} | {stages} |")
            (root / "fewshot.md").write_text("\n".join(rows) + "\n")
    scored = next((r for r in sorted(root.glob("runs/*")) if (r / "config.yaml").is_file()), None)
    if scored is not None:
        (root / "fewshot.md").write_text("\n".join(rows) + "\n\n" + hold_first_frame(scored) + "\n")
    print((root / "fewshot.md").read_text())


if __name__ == "__main__":
    main()
