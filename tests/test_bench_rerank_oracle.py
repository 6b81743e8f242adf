"""bench/rerank_oracle.py: the oracle keeps the branch that executes best, and every picker is judged against it."""

from __future__ import annotations

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from conftest import load_bench


def load():
    return load_bench("rerank_oracle")


def test_the_oracle_orders_outcomes_by_stage_then_end_stage_then_progress_and_ties_go_first():
    bench = load()
    assert bench.oracle_pick([(1, 1, 0.9), (2, 0, 0.1), (2, 1, 0.0)]) == 2
    assert bench.oracle_pick([(2, 2, 0.3), (2, 2, 0.5)]) == 1
    assert bench.oracle_pick([(0, 0, 0.2), (0, 0, 0.2), (0, 0, 0.2)]) == 0


def test_pickers_are_scored_against_the_branch_outcomes():
    bench = load()
    plans = [  # the branches reach different stages: the oracle's and `good`'s picks reach the best one
        {"outcomes": [(1, 1, 0.2), (2, 2, 0.6), (1, 1, 0.4), (2, 2, 0.5)], "oracle": 1,
         "scores": {"good": [0.1, 0.9, 0.3, 0.5], "bad": [0.9, 0.1, 0.5, 0.3]}, "picks": {"good": 1, "bad": 0}},
        # all reach stage 1: only progress tells them apart
        {"outcomes": [(1, 1, 0.3), (1, 1, 0.1), (1, 1, 0.2), (1, 1, 0.0)], "oracle": 0,
         "scores": {"good": [0.4, 0.2, 0.3, 0.1], "bad": [0.1, 0.3, 0.2, 0.4]}, "picks": {"good": 0, "bad": 3}},
    ]
    good, bad = bench.pick_stats(plans, "good"), bench.pick_stats(plans, "bad")
    assert good == {"plans": 2, "stage_plans": 1, "best_stage": 1.0, "top_progress": 1.0, "rank_corr": 1.0,
                    "regret": 0.0}
    assert bad["best_stage"] == 0.0 and bad["top_progress"] == 0.0 and bad["rank_corr"] == pytest.approx(-1.0)
    assert bad["regret"] == pytest.approx(((0.6 - 0.2) + (0.3 - 0.0)) / 2)
    chance = bench.pick_stats(plans, "random")
    assert chance["best_stage"] == 0.5 and chance["top_progress"] == 0.25 and chance["rank_corr"] == 0.0
    assert chance["regret"] == pytest.approx(((0.6 - 0.425) + (0.3 - 0.15)) / 2)
    first = bench.pick_stats(plans, "first")
    assert first["best_stage"] == 0.0 and first["top_progress"] == 0.5
    assert bench.pick_stats(plans, "oracle")["regret"] == 0.0
    assert bench.spearman([1, 1, 1], [0.1, 0.2, 0.3]) is None


def test_the_bench_runs_the_oracle_row_on_a_tiny_run_and_resumes_it(tiny_run, tmp_path, monkeypatch):
    from vidar.checkpoints import save_weights
    from vidar.progress import ProgressModel, ProgressModule

    bench = load()
    model = ProgressModel(width=4)
    weights = save_weights(ProgressModule(model, 1.0, 0, 0.0), tmp_path / "progress.safetensors", model.identity)
    out = tmp_path / "oracle"
    argv = ["--run", str(tiny_run), "--out", str(out), "--episodes", "2", "--candidates", "2", "--max-steps", "24",
            "--steps", "1", "--rerankers", "consensus,heuristic", "--progress-model", str(weights)]
    text = bench.main(argv)
    lines = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == [100000, 100001]
    for line in lines:
        assert line["steps"] == 24 and line["plans"]
        for plan in line["plans"]:
            assert len(plan["outcomes"]) == 2 and plan["oracle"] == bench.oracle_pick([tuple(o) for o in plan["outcomes"]])
            assert set(plan["picks"]) == {"consensus", "heuristic"} and len(plan["scores"]["heuristic"]) == 2
    results = json.loads((out / "results.json").read_text())
    assert results["episodes"] == 2 and results["policy"] == "vidar_k2_oracle"
    assert "| consensus |" in text and "| random |" in text
    # the same command again builds nothing: both episodes are kept from the journal, and the row pairs with itself
    monkeypatch.setattr(bench, "build", lambda args: pytest.fail("a finished row was evaluated again"))
    again = bench.main([*argv, "--against", f"itself={out}"])
    assert "| itself | " in again and "+0.00 (+0.00, +0.00)" in again
