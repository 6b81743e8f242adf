"""Summarise IDM runs (a lambda sweep, ResNet vs MIDM): one row per run, every split, as CSV, markdown and a plot.

A multirun of `python -m vidar train -m target=idm ...` writes the summary into its sweep folder when
it ends (the Hydra callback `IDMSweepSummary`, configured in conf/train.yaml): `idm_summary.csv`,
`idm_summary.md` and `idm_summary.png` (accuracy and L1 of each split against lambda, log scale, and
for masked IDMs the mask coverage: the fraction of pixels the hard mask lets through).
To summarise finished runs again, or runs from several sweeps together:

    python -m vidar.idm.sweep RUN_OR_SWEEP_DIR [...] [--out DIR]

Each folder is a training run holding idm/metrics.json, or a sweep folder whose run subfolders
(0/, 1/, ...) hold one.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

from vidar.errors import DataError

log = logging.getLogger(__name__)
METRICS = Path("idm") / "metrics.json"
NAMES = ("idm_summary.csv", "idm_summary.md", "idm_summary.png")


def find_runs(dirs: list[Path]) -> list[Path]:
    """The metrics files of the given run folders, expanding sweep folders into their runs."""
    files = []
    for folder in dirs:
        if (folder / METRICS).is_file():
            files.append(folder / METRICS)
            continue
        found = sorted(folder.glob(f"*/{METRICS.as_posix()}"), key=lambda p: _run_order(p.parent.parent.name))
        if not found:
            raise DataError(f"{folder} holds no {METRICS} (nor do its subfolders); train with target=idm first")
        files.extend(found)
    return files


def _run_order(name: str) -> tuple[int, str]:
    return (int(name), "") if name.isdigit() else (1 << 30, name)


def read_row(path: Path) -> dict[str, Any]:
    """One row from a metrics.json written by `vidar train target=idm`: the run and each split's figures."""
    try:
        data = json.loads(path.read_text())
        splits = data.get("splits") or {data["split"]: data}  # metrics.json before per-split summaries
        row: dict[str, Any] = {"run": str(path.parent.parent), "idm": data["idm"],
                               "mask_weight": data["params"].get("mask_weight")}
    except (OSError, ValueError, KeyError) as exc:
        raise DataError(f"{path} is not an IDM metrics.json ({exc}); rerun its training") from exc
    for split, figures in splits.items():
        row[f"accuracy/{split}"] = figures["accuracy"]
        row[f"l1/{split}"] = figures["l1"]
        row[f"items/{split}"] = figures["items"]
        if "mask_coverage" in figures:  # masked IDMs: the fraction of pixels the regressor sees
            row[f"mask/{split}"] = figures["mask_coverage"]
    return row


def split_names(rows: list[dict[str, Any]]) -> list[str]:
    """Every split that appears in the rows, in order of first appearance."""
    names: dict[str, None] = {}
    for row in rows:
        names.update((key.split("/", 1)[1], None) for key in row if key.startswith("accuracy/"))
    return list(names)


def write_outputs(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """idm_summary.csv, .md and .png in `out`; rows sorted by idm, then by lambda from large to small."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: (r["idm"], r["mask_weight"] is None, -(r["mask_weight"] or 0.0)))
    splits = split_names(rows)
    csv_path, md_path, png_path = (out / name for name in NAMES)
    masked = [s for s in splits if any(f"mask/{s}" in r for r in rows)]
    columns = ["run", "idm", "mask_weight", *(f"{k}/{s}" for s in splits for k in ("accuracy", "l1", "items")),
               *(f"mask/{s}" for s in masked)]
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(rows)
    header = ["idm", "lambda", *(f"acc. {s}" for s in splits), *(f"L1 {s}" for s in splits),
              *(f"mask {s}" for s in masked), "run"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["idm"], "-" if r["mask_weight"] is None else f"{r['mask_weight']:g}"]
        cells += [f"{100 * r[f'accuracy/{s}']:.1f}%" if f"accuracy/{s}" in r else "" for s in splits]
        cells += [f"{r[f'l1/{s}']:.4f}" if f"l1/{s}" in r else "" for s in splits]
        cells += [f"{100 * r[f'mask/{s}']:.1f}%" if f"mask/{s}" in r else "-" for s in masked]
        lines.append("| " + " | ".join([*cells, r["run"]]) + " |")
    md_path.write_text("\n".join(lines) + "\n")
    swept = [r for r in rows if r["mask_weight"]]
    panels = [("accuracy", "accuracy"), ("l1", "L1 error"), *([("mask", "mask coverage")] if masked else [])]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.8))
    for ax, (key, label) in zip(axes, panels):
        for split in splits:
            points = [(r["mask_weight"], r[f"{key}/{split}"]) for r in swept if f"{key}/{split}" in r]
            if points:
                ax.plot(*zip(*points), "o-", label=split)
        ax.set_xscale("log")
        ax.set_xlabel("lambda (idm.mask_weight)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    if swept:  # runs without a mask (ResNet rows) have no lambda to plot
        axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return [csv_path, md_path, png_path]


def summarise(dirs: list[Path], out: Path) -> list[Path]:
    """Read every run under `dirs` and write the three summary files into `out`."""
    paths = write_outputs([read_row(p) for p in find_runs(dirs)], out)
    for path in paths:
        log.info("wrote %s", path)
    return paths


class IDMSweepSummary(Callback):
    """Hydra callback: when a multirun ends, summarise the IDM runs of its sweep folder (if it trained any)."""

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        sweep = Path(str(config.hydra.sweep.dir))
        if not any(sweep.glob(f"*/{METRICS.as_posix()}")):
            return
        summarise([sweep], sweep)


def main(argv: list[str] | None = None) -> None:
    """Parse the run folders and write the summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders or sweep folders")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: the first folder given)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    summarise(args.runs, args.out or args.runs[0])


if __name__ == "__main__":
    main()
