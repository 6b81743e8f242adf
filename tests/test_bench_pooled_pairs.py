"""bench/pooled_pairs.py: a row against K = 1 pooled over several evaluations, each paired on its own seeds."""

from __future__ import annotations

import json

import pytest

from conftest import load_bench
from test_bench_cpu_policy import results


def write(folder, name, rewards, first_seed=100000):
    (folder / name).mkdir(parents=True)
    data = results(rewards)
    for row in data["per_episode"]:
        row["seed"] += first_seed - 100000
    (folder / name / "results.json").write_text(json.dumps(data))


def test_pooling_pairs_each_folder_on_its_own_seeds_and_tests_the_seeds_that_differ(tmp_path):
    bench = load_bench("pooled_pairs")
    assert bench.sign_test(10, 0) == pytest.approx(2 * 0.5**10)
    assert bench.sign_test(3, 3) == 1.0 and bench.sign_test(0, 0) == 1.0
    a, b = tmp_path / "a", tmp_path / "b"
    write(a, "vidar_k1", [4, 0, 0, 0, 1])          # 1 success of 5
    write(a, "vidar_k4_x", [4, 4, 4, 0, 1])        # 3 of 5: 2 seeds won
    write(b, "vidar_k1", [4, 4, 2], 100040)         # other seeds: 2 of 3
    write(b, "vidar_k4_x", [4, 0, 2, 4], 100040)   # a fourth seed K = 1 lacks is left out; 1 lost
    result = bench.pooled([a, b], "vidar_k4_x")
    assert (result["episodes"], result["reference"], result["row"]) == (8, 3, 4)
    assert (result["won"], result["lost"]) == (2, 1) and result["p"] == pytest.approx(1.0)
    assert result["success"][0] == pytest.approx(1 / 8)
    assert result["max_stage"][0] == pytest.approx((0 + 4 + 4 + 0 + 0 + 0 - 4 + 0) / 8)
    text = bench.main([str(a), str(b), "--row", "vidar_k4_x"])
    assert text.startswith("vidar_k4_x against vidar_k1, 8 paired episodes: 4 against 3 successes, +0.125")
    with pytest.raises(SystemExit, match="vidar_k4_y/results.json is missing"):
        bench.main([str(a), "--row", "vidar_k4_y"])


def test_two_runs_are_paired_on_the_seeds_both_evaluated(tmp_path):
    bench = load_bench("pooled_pairs")
    run_a, run_b, more_a, more_b = (tmp_path / n for n in ("a", "b", "a2", "b2"))
    write(run_a, "vidar_k1", [4, 0, 0, 1])
    write(run_b, "vidar_k1", [4, 4, 0, 4, 4])      # a fifth seed run_a lacks is left out
    write(more_a, "vidar_k1", [0, 4], 100040)
    write(more_b, "vidar_k1", [0, 0], 100040)
    result = bench.pooled([run_b, more_b], "vidar_k1", reference_outs=[run_a, more_a])
    assert (result["episodes"], result["reference"], result["row"]) == (6, 2, 3)
    assert (result["won"], result["lost"]) == (2, 1)
    assert result["success"][0] == pytest.approx(1 / 6)
    text = bench.main([str(run_b), str(more_b), "--row", "vidar_k1", "--reference-outs", str(run_a), str(more_a)])
    assert text.startswith("vidar_k1 against vidar_k1, 6 paired episodes: 3 against 2 successes")
    with pytest.raises(SystemExit, match="gives 1 folders for 2 OUT folders"):
        bench.main([str(run_b), str(more_b), "--row", "vidar_k1", "--reference-outs", str(run_a)])
