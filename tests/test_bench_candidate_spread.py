"""bench/candidate_spread.py's per-clip metrics on crafted candidates (the run-based path: tests/test_progress.py)."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import load_bench


def load():
    return load_bench("candidate_spread")


def test_spread_is_the_mean_pairwise_distance_in_joint_ranges_and_best_of_k_the_closest_candidate():
    bench = load()
    joint_range = torch.tensor([2.0, 1.0])
    actions = torch.zeros(3, 2)  # 3 frames, 2 joints, all zero
    reads = torch.stack([torch.zeros(3, 2), torch.full((3, 2), 0.1), torch.tensor([[0.2, 0.0]] * 3)])
    real = torch.zeros(3, 3, 4, 4)
    videos = torch.stack([real, real + 0.2, real - 0.2])
    row = bench.per_clip(videos, reads, real, actions, joint_range)
    # pairs (0,1): (0.05 + 0.1) / 2; (0,2): (0.1 + 0) / 2; (1,2): (0.05 + 0.1) / 2 -> mean 0.0667 of the range
    assert row["spread_pct"] == pytest.approx(100 * (0.075 + 0.05 + 0.075) / 3)
    assert row["l1_mean"] == pytest.approx((0.0 + 0.1 + 0.1) / 3) and row["l1_best"] == 0.0
    assert row["l1_of_mean"] == pytest.approx((0.1 + 0.1 / 3) / 2)  # the reads' mean: 0.1 and 0.033 per frame
    exact = 10 * math.log10(4 / 1e-10)  # an exact match: the error floored at 1e-10
    assert row["psnr"] == pytest.approx((exact + 2 * 10 * math.log10(4 / 0.04)) / 3)
    same = bench.per_clip(torch.stack([real, real]), torch.stack([actions, actions]), real, actions, joint_range)
    assert same["spread_pct"] == 0.0 and same["psnr_between"] == pytest.approx(exact)


def test_the_shared_error_is_what_no_choice_among_the_candidates_removes():
    bench = load()
    actions = torch.zeros(50, 3)
    offset = torch.full((50, 3), 0.3)  # every candidate off by the same 0.3: all of the error shared
    assert bench.shared_error(torch.stack([offset] * 4), actions) == pytest.approx(1.0)
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(4000, 50, 3, generator=generator)  # independent errors of mean 0: none shared
    assert abs(bench.shared_error(noise, actions)) < 0.01
    both = offset + torch.randn(400, 50, 3, generator=generator) * 0.3  # bias^2 = variance: half shared
    assert bench.shared_error(both, actions) == pytest.approx(0.5, abs=0.03)


def test_a_setting_is_name_sampler_and_eta():
    bench = load()
    assert bench.parse_setting("eta1=euler:1") == ("eta1", "euler", 1.0)
    assert bench.parse_setting("unipc=unipc") == ("unipc", "unipc", 0.0)
    with pytest.raises(SystemExit, match="NAME=SAMPLER:ETA"):
        bench.parse_setting("bad=euler:x")
