"""bench/video_batch_speed.py's arguments (its timing on a run: tests/test_progress.py)."""

from __future__ import annotations

import pytest

from conftest import load_bench


def test_the_batch_sizes_are_positive_integers_and_anything_else_is_refused_by_name(capsys):
    bench = load_bench("video_batch_speed")
    assert bench.batch_sizes("4,8") == [4, 8] and bench.batch_sizes("16") == [16]
    for bad in ("4,a", "0,4", ""):
        with pytest.raises(SystemExit) as exit_info:
            bench.main(["--run", "RUN", "--batches", bad])
        assert exit_info.value.code == 2 and f"positive batch sizes such as 4,8; got '{bad}'" in capsys.readouterr().err


def test_a_size_is_a_name_and_backbone_params_parsed_as_yaml_and_anything_else_is_refused_by_name():
    bench = load_bench("video_batch_speed")
    assert bench.model_sizes(["d128=dim=128,heads=4", "t2=patch_size=[2,2,2],depth=2"]) == {
        "d128": {"dim": 128, "heads": 4}, "t2": {"patch_size": [2, 2, 2], "depth": 2}}
    for bad in (["d128"], ["run=dim=128"], ["d=dim"], ["d=dim="], ["d==128"], ["d=dim=1", "d=depth=2"]):
        with pytest.raises(SystemExit, match=r"give NAME=KEY=VALUE\[,KEY=VALUE...\] with a new NAME"):
            bench.model_sizes(bad)
