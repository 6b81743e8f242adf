"""Success against training minutes: evaluations of one recipe's checkpoints (each an `eval` results.json,
e.g. a `bench/cpu_policy.py` row of a run stopped at that step) as points of a curve per series.

Run: python bench/success_curve.py --point "K=1=12.0:OUT_1000/vidar_k1" --point "K=1=23.5:OUT_2000/vidar_k1" ...
     --out DIR
Each point is SERIES=MINUTES:DIR (DIR holds results.json). Writes DIR/success_curve.{md,png}: the success rate
and the mean highest reward stage (0-4) of every point, against the minutes of training behind it.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Point:
    series: str
    minutes: float
    episodes: int
    success: float
    mean_stage: float
    stage_rates: tuple[float, ...]


def parse_point(text: str) -> tuple[str, float, Path]:
    """SERIES=MINUTES:DIR -> its parts (the series may itself hold '=')."""
    head, sep, folder = text.partition(":")
    series, _, minutes = head.rpartition("=")
    if not sep or not series or not folder:
        raise SystemExit(f"--point {text!r}: write SERIES=MINUTES:DIR, e.g. 'K=4 progress=23.5:OUT/vidar_k4_progress'")
    return series, float(minutes), Path(folder)


def read_point(series: str, minutes: float, folder: Path) -> Point:
    results = json.loads((folder / "results.json").read_text())
    rewards = [int(e["max_reward"]) for e in results["per_episode"]]
    return Point(series, minutes, len(rewards), float(results["success_rate"]), sum(rewards) / len(rewards),
                 tuple(float(v) for v in results["stage_rates"].values()))


def table(points: list[Point]) -> str:
    lines = ["| series | training minutes | episodes | success | mean highest stage | reward stages 1-4 |",
             "|---|---|---|---|---|---|"]
    for p in sorted(points, key=lambda p: (p.series, p.minutes)):
        stages = ", ".join(f"{v:.2f}" for v in p.stage_rates)
        lines.append(f"| {p.series} | {p.minutes:g} | {p.episodes} | {p.success:.2f} | {p.mean_stage:.2f} | {stages} |")
    return "\n".join(lines)


def plot(points: list[Point], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for series in sorted({p.series for p in points}):
        mine = sorted((p for p in points if p.series == series), key=lambda p: p.minutes)
        axes[0].plot([p.minutes for p in mine], [p.success for p in mine], "o-", label=series)
        axes[1].plot([p.minutes for p in mine], [p.mean_stage for p in mine], "o-", label=series)
    for ax, label, top in zip(axes, ("success rate", "mean highest reward stage"), (1.0, 4.0)):
        ax.set_xlabel("training minutes (2 CPU cores)")
        ax.set_ylabel(label)
        ax.set_ylim(-0.05 * top, 1.05 * top)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--point", action="append", required=True, metavar="SERIES=MINUTES:DIR")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    points = [read_point(*parse_point(text)) for text in args.point]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = table(points)
    (out / "success_curve.md").write_text(text + "\n")
    plot(points, out / "success_curve.png")
    print(text)
    return text


if __name__ == "__main__":
    main()
