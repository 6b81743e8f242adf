"""Test-time scaling pooled over several comparisons: in each OUT folder of `bench/cpu_policy.py` (another run,
or other seeds of the same run), a row's episodes paired with the same folder's vidar_k1 on the same seeds; the
paired differences of all the folders together, with a 95% bootstrap interval (the differences resampled as one
set, 2,000 times) and the exact two-sided sign test on the seeds where the two rows differ (McNemar's exact test).
With --reference-outs, each OUT's row is paired with the reference row of the matching folder instead: two runs
compared on the same seeds.

Run: python bench/pooled_pairs.py --row vidar_k4_consensus OUT_A OUT_A_more OUT_B ...
     python bench/pooled_pairs.py --row vidar_k1 OUT_C OUT_C_more --reference-outs OUT_B OUT_B_more
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from cpu_policy import by_seed, paired


def sign_test(won: int, lost: int) -> float:
    """Two-sided exact binomial p-value of `won` against `lost` under no difference (1.0 when there are none)."""
    n = won + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(won, lost) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def episodes_of(out: Path, name: str) -> dict[int, dict]:
    path = out / name / "results.json"
    if not path.is_file():
        raise SystemExit(f"{path} is missing: run bench/cpu_policy.py with --out {out} and that row first")
    return by_seed(json.loads(path.read_text()))


def pairs(out: Path, row: str, reference: str, reference_out: Path | None = None) -> list[tuple[dict, dict]]:
    """(reference episode, row episode) for each seed both rows hold: `row` of `out`, `reference` of
    `reference_out` (by default `out` too)."""
    base, other = episodes_of(reference_out or out, reference), episodes_of(out, row)
    return [(base[s], other[s]) for s in sorted(set(base) & set(other))]


def pooled(outs: list[Path], row: str, reference: str = "vidar_k1",
           reference_outs: list[Path] | None = None) -> dict:
    if reference_outs is not None and len(reference_outs) != len(outs):
        raise SystemExit(f"--reference-outs gives {len(reference_outs)} folders for {len(outs)} OUT folders: give "
                         "one for each, in the same order")
    episodes = [pair for out, ref in zip(outs, reference_outs or [None] * len(outs))
                for pair in pairs(out, row, reference, ref)]
    if not episodes:
        raise SystemExit(f"no seed is in both {reference} and {row} of {', '.join(map(str, outs))}")
    base = np.array([float(a["success"]) for a, _ in episodes])
    other = np.array([float(b["success"]) for _, b in episodes])
    won, lost = int(((other == 1) & (base == 0)).sum()), int(((other == 0) & (base == 1)).sum())
    stage = paired(np.array([float(b["max_reward"]) for _, b in episodes]),
                   np.array([float(a["max_reward"]) for a, _ in episodes]))
    return {"episodes": len(episodes), "reference": int(base.sum()), "row": int(other.sum()),
            "success": paired(other, base), "won": won, "lost": lost, "p": sign_test(won, lost), "max_stage": stage}


def line(row: str, reference: str, result: dict) -> str:
    mean, low, high = result["success"]
    s_mean, s_low, s_high = result["max_stage"]
    return (f"{row} against {reference}, {result['episodes']} paired episodes: {result['row']} against "
            f"{result['reference']} successes, {mean:+.3f} (95% CI {low:+.3f}, {high:+.3f}); seeds won / lost "
            f"{result['won']} / {result['lost']}, sign test p = {result['p']:.3f}; highest stage {s_mean:+.3f} "
            f"({s_low:+.3f}, {s_high:+.3f})")


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("outs", nargs="+", type=Path, help="OUT folders of bench/cpu_policy.py")
    parser.add_argument("--row", required=True, help="the row paired against --reference, e.g. vidar_k4_consensus")
    parser.add_argument("--reference", default="vidar_k1")
    parser.add_argument("--reference-outs", nargs="+", type=Path, default=None, metavar="OUT",
                        help="take --reference from these folders, one for each OUT in the same order (another run's "
                             "evaluation on the same seeds) instead of from the OUT folders themselves")
    args = parser.parse_args(argv)
    result = pooled(args.outs, args.row, args.reference, args.reference_outs)
    text = line(args.row, args.reference, result)
    print(text)
    return text


if __name__ == "__main__":
    main()
