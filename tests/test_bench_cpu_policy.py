"""bench/cpu_policy.py's table: paired differences against K = 1 on the same seeds, with bootstrap intervals."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from conftest import load_bench

ROOT = Path(__file__).resolve().parents[1]


def load():
    return load_bench("cpu_policy")


def results(max_rewards: list[int], clipped: tuple[int, int] | None = None) -> dict:
    rows = [{"seed": 100000 + i, "max_reward": m, "success": m == 4} for i, m in enumerate(max_rewards)]
    if clipped is not None:  # every episode 400 steps, `clipped` = (any entry, an arm joint) clipped in each
        for row in rows:
            row.update(steps=400, clipped_steps=clipped[0], clipped_arm_steps=clipped[1])
    return {"episodes": len(rows), "success_rate": sum(r["success"] for r in rows) / len(rows),
            "stage_rates": {str(s): sum(m >= s for m in max_rewards) / len(rows) for s in range(1, 5)},
            "per_episode": rows}


def test_the_table_pairs_rows_by_seed_and_says_when_a_difference_is_beyond_the_noise(tmp_path):
    bench = load()
    mean, low, high = bench.paired([4] * 20, [1] * 20)
    assert (mean, low, high) == (3.0, 3.0, 3.0)
    mean, low, high = bench.paired([1, 0] * 10, [0, 1] * 10)
    assert mean == 0.0 and low < 0 < high  # as often better as worse: no difference shown
    for name, rewards, clipped in [("vidar_k1", [1, 0, 2, 0] * 5, (30, 2)), ("vidar_k4_progress", [4, 2, 4, 1] * 5, None),
                                   ("vidar_k4_random", [0, 1, 2, 0] * 5, (0, 0))]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(results(rewards, clipped)))
    text = bench.main(["--run", "RUN", "--out", str(tmp_path), "--rerankers", "progress,random,heuristic",
                       "--summarize"])
    lines = {line.split(" | ")[0].strip("| "): line for line in text.splitlines()[2:]}
    assert set(lines) == {"vidar_k1", "vidar_k4_progress", "vidar_k4_random"}  # a row not run is left out
    assert "| +0.50 (+0.25, +0.75) | 10 / 0 |" in lines["vidar_k4_progress"]  # 10 of 20 more, beyond the noise
    assert "| 0 / 0 |" in lines["vidar_k4_random"] and "| - | - | - |" in lines["vidar_k1"]
    assert "+2.00" in lines["vidar_k4_progress"].split(" | ")[-2]
    assert lines["vidar_k1"].endswith("| 600 of 8000 (40) |") and lines["vidar_k4_random"].endswith("| 0 of 8000 (0) |")
    assert lines["vidar_k4_progress"].endswith("| - |")  # results from before arm joints were counted apart
    assert (tmp_path / "cpu_policy_table.md").read_text().strip() == text


def test_bc_runs_become_named_rows_and_each_replan_step_count_guidance_smoothing_eta_or_idm_a_copy_of_the_vidar_rows():
    import argparse

    table = load().rows(argparse.Namespace(run="R", rerankers="progress", replan="2,4", steps="20", guidance="1,4.5", smooth="3", eta="1",
                                           idm_run=["r4k=/runs/idm"], bc_run=["bc10=/runs/a", "/runs/b"],
                                           reranker_row=["low=progress reranker.params.weights={progress:-1.0}"]))
    low = table["vidar_k4_low"]
    assert low[low.index("reranker=progress") + 1] == "reranker.params.weights={progress:-1.0}"
    assert {"policy.candidates=4", "policy.mode=open_loop"} <= set(low)
    assert table["bc10"] == ["policy=bc", "policy.run=/runs/a"] and table["bc"] == ["policy=bc", "policy.run=/runs/b"]
    assert list(table)[:2] == ["vidar_k1", "vidar_k4_progress"] and "policy.mode=open_loop" in table["vidar_k1"]
    replan = table["vidar_k4_progress_replan2"]
    assert {"policy.mode=receding_horizon", "policy.replan_every=2", "policy.candidates=4", "reranker=progress"} <= set(replan)
    assert "policy.mode=open_loop" not in replan and "policy.replan_every=4" in table["vidar_k1_replan4"]
    assert {"policy.mode=open_loop", "policy.steps=20"} <= set(table["vidar_k1_steps20"])
    assert {"policy.guidance_scale=1.0", "policy.steps=10", "policy.candidates=1"} <= set(table["vidar_k1_cfg1"])
    assert "policy.guidance_scale=4.5" in table["vidar_k4_progress_cfg4.5"]
    assert {"policy.run=R", "policy.idm_run=/runs/idm", "policy.candidates=4"} <= set(table["vidar_k4_progress_idm_r4k"])
    assert "policy.idm_run=/runs/idm" not in table["vidar_k1"]
    assert {"policy.smooth_frames=3", "policy.mode=open_loop", "policy.candidates=1"} <= set(table["vidar_k1_smooth3"])
    assert not any("smooth_frames" in o for o in table["vidar_k1"])
    eta = table["vidar_k4_progress_eta1"]  # stochastic Euler: the base rows' UniPC replaced, not given twice
    assert {"policy.sampler=euler", "policy.eta=1.0", "policy.candidates=4", "policy.steps=10"} <= set(eta)
    assert "policy.sampler=unipc" not in eta and [o.partition("=")[0] for o in eta].count("policy.sampler") == 1
    assert "policy.sampler=unipc" in table["vidar_k1"] and not any("policy.eta" in o for o in table["vidar_k1"])
    assert list(load().only(table, "vidar_k4_progress_eta1")) == ["vidar_k1", "vidar_k4_progress_eta1"]
    assert load().only(table, "") == table
    with pytest.raises(SystemExit, match="--only vidar_k9: not a row"):
        load().only(table, "vidar_k9")
    assert set(load().rows(argparse.Namespace(run="R", rerankers="", replan="", steps="", guidance="", smooth="", eta="", idm_run=[],
                                              bc_run=[], reranker_row=[]))) == {"vidar_k1"}
    with pytest.raises(SystemExit, match="NAME=RUN"):
        load().rows(argparse.Namespace(run="R", rerankers="", replan="", steps="", guidance="", smooth="", eta="", idm_run=["/runs/idm"],
                                       bc_run=[], reranker_row=[]))
    with pytest.raises(SystemExit, match="NAME=RERANKER"):
        load().rows(argparse.Namespace(run="R", rerankers="", replan="", steps="", guidance="", smooth="", eta="", idm_run=[], bc_run=[],
                                       reranker_row=["low="]))


def test_the_success_curve_puts_each_evaluation_at_its_training_minutes(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("success_curve", ROOT / "bench" / "success_curve.py")
    curve = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "success_curve", curve)  # its dataclass looks its module up
    spec.loader.exec_module(curve)
    for name, rewards in {"early": [0, 1, 0, 1], "late": [4, 2, 4, 1]}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(results(rewards)))
    text = curve.main(["--point", f"K=1=30:{tmp_path / 'late'}", "--point", f"K=1=10:{tmp_path / 'early'}",
                       "--out", str(tmp_path / "out")])
    rows = text.splitlines()[2:]
    assert rows[0].startswith("| K=1 | 10 | 4 | 0.00 | 0.50 |") and rows[1].startswith("| K=1 | 30 | 4 | 0.50 | 2.75 |")
    assert (tmp_path / "out" / "success_curve.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="SERIES=MINUTES:DIR"):
        curve.parse_point("no-minutes")


def test_a_row_with_fewer_episodes_than_asked_is_evaluated_again(tmp_path, monkeypatch):
    import argparse

    bench = load()
    calls = []
    monkeypatch.setattr(bench.subprocess, "run", lambda command, **kw: calls.append(command))
    args = argparse.Namespace(out=str(tmp_path), episodes=4, seed=100000)
    for name, rewards in {"done": [1, 0, 2, 0], "partial": [1, 0]}.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(json.dumps(results(rewards)))
    assert bench.run_row("done", ["policy=bc"], args)["episodes"] == 4 and calls == []
    bench.run_row("partial", ["policy=bc"], args)  # eval resumes it from its episodes.jsonl
    assert len(calls) == 1 and f"hydra.run.dir={tmp_path / 'partial'}" in calls[0] and "episodes=4" in calls[0]
    with pytest.raises(SystemExit, match="no vidar_k1 row"):
        bench.main(["--run", "RUN", "--out", str(tmp_path / "empty"), "--rerankers", "progress", "--summarize"])
