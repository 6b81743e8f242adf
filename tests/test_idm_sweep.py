"""The IDM sweep summary: a multirun over lambda ends with one table (CSV, markdown) and a plot of every split."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from conftest import TINY

from vidar.errors import DataError
from vidar.idm.sweep import NAMES, main, read_row


def test_lambda_multirun_writes_one_summary_over_its_runs(run_cli, tmp_path: Path) -> None:
    result = run_cli("train", "-m", *TINY, "target=idm", "idm=midm", "idm.params.width=4", 
                     "idm.mask_weight=0.1,0.001", f"hydra.sweep.dir={tmp_path}")
    assert result.returncode == 0, result.stderr[-2000:]
    for name in NAMES:
        assert (tmp_path / name).stat().st_size > 0, name
    with (tmp_path / "idm_summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [float(r["mask_weight"]) for r in rows] == [0.1, 0.001]
    assert {Path(r["run"]).name for r in rows} == {"0", "1"}
    for row in rows:
        assert 0 <= float(row["accuracy/val"]) <= 1 and float(row["l1/train"]) > 0
        assert 0 <= float(row["mask/val"]) <= 1
    table = (tmp_path / "idm_summary.md").read_text().splitlines()
    assert table[0].startswith("| idm | lambda | acc. train | acc. val |") and len(table) == 4
    assert "| mask train | mask val |" in table[0]
    # summarising again by hand, into another folder, gives the same table
    main([str(tmp_path), "--out", str(tmp_path / "again")])
    assert (tmp_path / "again" / "idm_summary.md").read_text().splitlines() == table


def test_unreadable_metrics_and_empty_folders_are_data_errors(tmp_path: Path) -> None:
    bad = tmp_path / "run" / "idm" / "metrics.json"
    bad.parent.mkdir(parents=True)
    bad.write_text("{not json")
    with pytest.raises(DataError, match="not an IDM metrics.json"):
        read_row(bad)
    with pytest.raises(DataError, match="holds no"):
        main([str(tmp_path / "run" / "idm")])


def test_resnet_rows_alone_summarise_without_a_lambda_plot_warning(tmp_path: Path) -> None:
    import warnings

    from vidar.idm.sweep import write_outputs

    rows = [{"run": str(tmp_path / name), "idm": "resnet", "mask_weight": None, "accuracy/clean": acc,
             "l1/clean": 0.01, "items/clean": 640} for name, acc in (("a", 0.939), ("b", 0.955))]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels found" would raise here
        paths = write_outputs(rows, tmp_path / "out")
    assert all(p.stat().st_size > 0 for p in paths)
    table = (tmp_path / "out" / "idm_summary.md").read_text().splitlines()
    assert [line.split(" | ")[2] for line in table[2:]] == ["93.9%", "95.5%"]
