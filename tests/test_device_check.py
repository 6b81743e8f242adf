"""bench/device_check.py, the accelerator check, run at tiny size on CPU so it is known to work before a GPU is lent."""

from __future__ import annotations

import json

from conftest import load_bench


def test_the_device_check_runs_every_part_and_writes_its_figures(tmp_path):
    module = load_bench("device_check")
    report = module.main(["--tiny", "--out", str(tmp_path / "check.json")])
    assert json.loads((tmp_path / "check.json").read_text()) == json.loads(json.dumps(report))
    # the recipe as conf/experiment/cpu_policy.yaml composes it (at tiny width): its patches, clips and minutes
    assert report["recipe_training"]["config"] == {"patch_size": [2, 2, 2], "dim": 32, "depth": 1,
                                                   "clip": [4, 8, 3, 72, 64], "video_minutes": 90.0}
    for precision in ("fp32", "bf16"):
        figures = report["recipe_training"][precision]
        assert figures["s_per_step"] > 0 and figures["steps_in_video_stage"] == int(90 * 60 / figures["s_per_step"])
    assert report["recipe_sampling"]["k3_s"] > 0 and report["recipe_sampling"]["k1_s"] > 0
    mfu = report["wan22_train_mfu"]
    assert mfu["blocks"] == 2 and mfu["tflop_per_step"] > 0 and 0 < mfu["mfu"]
    assert report["wan22_sampling"]["blocks"] == 2 and report["wan22_sampling"]["k3_over_k1"] > 0
