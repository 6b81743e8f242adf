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
