"""`python -m vidar convert` both ways, and ACT + LeRobot sources mixed in one training run."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

import lerobot_fixtures as F
from vidar.commands.train import train
from vidar.data.convert import convert
from vidar.data.datamodule import FrameDataModule, VideoDataModule
from vidar.data.formats import detect_format, open_episodes
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError, DataError

REFERENCE = Path(__file__).parent / "data" / "lerobot"
VIEWS = ("top", "left_wrist", "right_wrist")


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two uint8 pictures, in dB."""
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return float(10 * np.log10(255**2 / mse))


@pytest.fixture
def act(tmp_path) -> Path:
    """Three ACT-layout episodes of 30 steps with 48x64 cameras (numpy-rendered, smooth)."""
    ensure_synthetic_dataset(tmp_path / "act", episodes=3, num_steps=30, height=48, width=64)
    return tmp_path / "act"


def test_act_to_lerobot_to_act_keeps_signals_exactly_and_frames_within_compression_error(act, tmp_path):
    summary = convert(act, tmp_path / "lerobot", part_steps=7)
    assert summary == {"src": str(act), "from": "hdf5", "out": str(tmp_path / "lerobot"), "to": "lerobot",
                       "episodes": 3, "steps": 90}
    lerobot = tmp_path / "lerobot"
    info = json.loads((lerobot / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50 and info["total_frames"] == 90
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "av1"
    back = convert(lerobot, tmp_path / "act2")
    assert back["to"] == "hdf5" and sorted(p.name for p in (tmp_path / "act2").iterdir()) == [
        "episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5"]
    for original, converted, middle in zip(open_episodes(act), open_episodes(tmp_path / "act2"), open_episodes(lerobot)):
        a, b, m = original.read(), converted.read(), middle.read()
        for ep in (b, m):
            np.testing.assert_array_equal(ep.action, a.action)
            np.testing.assert_array_equal(ep.qpos, a.qpos)
            np.testing.assert_array_equal(ep.qvel, a.qvel)
            assert ep.instruction == a.instruction and ep.fps == a.fps
        for view in VIEWS:
            assert psnr(b.views[view], a.views[view]) > 25, view  # AV1 at crf 30, yuv420p, 48x64: 28-33 dB
    with h5py.File(tmp_path / "act2/episode_0.hdf5") as f:  # camera names survive the round trip
        assert sorted(f["/observations/images"]) == sorted(VIEWS)


def test_lerobot_metadata_holds_stats_with_quantiles_and_the_episode_table(act, tmp_path):
    convert(act, tmp_path / "lerobot")
    root = tmp_path / "lerobot"
    actions = np.concatenate([e.read_signals(slice(None))[1] for e in open_episodes(act)])
    stats = json.loads((root / "meta/stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(actions, 0.99, axis=0), rtol=1e-5, atol=1e-6)
    assert stats["action"]["count"] == [90] and np.shape(stats["observation.images.top"]["mean"]) == (3, 1, 1)
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in episodes] == [0, 30, 60]
    assert [e["videos/observation.images.top/from_timestamp"] for e in episodes] == [0.0, 0.6, 1.2]
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "__index_level_0__"]  # as pandas writes an unnamed index


def test_small_file_limits_spread_episodes_over_files_and_chunks_and_read_back_equal(act, tmp_path):
    convert(act, tmp_path / "split", chunks_size=2, data_files_size_in_mb=0.001, video_files_size_in_mb=0.001,
            codec="libx264")
    root = tmp_path / "split"
    assert len(list(root.glob("data/chunk-*/file-*.parquet"))) == 3
    assert (root / "data/chunk-001/file-000.parquet").is_file()
    assert len(list(root.glob("videos/observation.images.top/chunk-*/file-*.mp4"))) == 3
    assert json.loads((root / "meta/info.json").read_text())["features"]["observation.images.top"]["info"][
        "video.codec"] == "h264"
    for original, split in zip(open_episodes(act), open_episodes(root)):
        a, b = original.read(), split.read()
        np.testing.assert_array_equal(b.action, a.action)
        assert psnr(b.views["top"], a.views["top"]) > 25  # h264 at crf 30: 27-31 dB


def test_a_lerobot_dataset_converts_to_act_files_equal_to_reading_it(tmp_path):
    convert(REFERENCE / "v21_small_chunks", tmp_path / "act")
    files = sorted((tmp_path / "act").glob("*.hdf5"))
    assert [p.name for p in files] == ["episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5"]
    for source, converted in zip(open_episodes(REFERENCE / "v21_small_chunks"), open_episodes(tmp_path / "act")):
        a, b = source.read(), converted.read()
        np.testing.assert_array_equal(b.action, a.action)
        np.testing.assert_array_equal(b.views["top"], a.views["top"])  # decoded once, stored losslessly
        assert b.instruction == a.instruction and b.fps == 50.0
    with h5py.File(files[1]) as f:
        assert sorted(f["/observations/images"]) == ["cam_high", "cam_left_wrist", "cam_right_wrist"]


def test_convert_never_writes_into_existing_data_and_leaves_nothing_when_it_fails(act, tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "mine.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="already exists and is not empty"):
        convert(act, tmp_path / "taken")
    assert (tmp_path / "taken" / "mine.txt").read_text() == "keep me"
    old = os.umask(0o022)
    try:
        convert(act, tmp_path / "shared")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "shared").stat().st_mode) == 0o755  # not the temp folder's private 0700
    shutil.rmtree(tmp_path / "shared")
    with pytest.raises(ConfigError, match="already is a hdf5 dataset"):
        convert(act, tmp_path / "x", to="hdf5")
    # an episode with other cameras half way: an error naming it, and no output or partial folder left
    ensure_synthetic_dataset(tmp_path / "odd", episodes=1, num_steps=10, height=24, width=32)
    (tmp_path / "odd" / "episode_0000.hdf5").rename(act / "episode_0001b.hdf5")
    with pytest.raises(DataError, match=r"episode_0001b.hdf5: cameras .* a LeRobot dataset holds one camera layout"):
        convert(act, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["act", "odd", "taken"]


def test_act_recorder_files_need_an_instruction(tmp_path):
    root = tmp_path / "recorded"
    root.mkdir()
    with h5py.File(root / "episode_0.hdf5", "w") as f:  # as ACT's recorder writes: no vidar attributes
        f.create_dataset("/observations/images/cam_high", data=np.full((4, 24, 32, 3), 90, np.uint8))
        f.create_dataset("/observations/qpos", data=np.zeros((4, 14)))
        f.create_dataset("/action", data=np.ones((4, 14)))
    with pytest.raises(DataError, match="records no instruction .* instruction=TEXT"):
        convert(root, tmp_path / "out")
    convert(root, tmp_path / "out", instruction="fold the towel")
    ep = open_episodes(tmp_path / "out")[0].read()
    assert ep.instruction == "fold the towel" and ep.fps == 50.0 and ep.views["top"].mean() > 80


def test_convert_command_line(act, tmp_path, run_cli):
    done = run_cli("convert", f"src={act}", f"out={tmp_path / 'lr'}", "lerobot.codec=libx264",
                   f"hydra.run.dir={tmp_path / 'run'}")
    assert done.returncode == 0, done.stderr
    assert detect_format(tmp_path / "lr") == "lerobot" and "3 episodes (90 steps)" in done.stdout
    assert json.loads((tmp_path / "run/convert.json").read_text())["to"] == "lerobot"
    again = run_cli("convert", f"src={act}", f"out={tmp_path / 'lr'}", f"hydra.run.dir={tmp_path / 'run'}")
    assert again.returncode == 2 and "already exists and is not empty" in again.stderr


def test_an_act_and_a_lerobot_source_mix_in_one_pre_training_run_and_score_an_idm(act, tmp_path, compose_config):
    lerobot = F.write_v3(tmp_path / "lerobot", [30, 25], episodes_per_file=2)
    datamodule = VideoDataModule([{"root": str(act)}, {"root": str(lerobot), "format": "lerobot"}], num_frames=4,
                                 fps=10, height=48, width=32, batch_size=4, val_episodes=0, samples_per_episode=2)
    datamodule.setup("fit")
    assert [len(d) for d in datamodule.train_sets] == [6, 4]
    prompts = {item["prompt"].rsplit(": ", 1)[1] for d in datamodule.train_sets for item in d}
    assert prompts == {"move the two arms", "pick the cube", "insert the peg"}
    frames = FrameDataModule([{"root": str(act)}], 48, 32, batch_size=4, eval_sources={"lr": {"root": str(lerobot)}})
    assert frames.val_names == ["val", "lr"] and len(frames.val_dataloader()[1].dataset) == 55  # an IDM split too
    cfg = compose_config("target=video", "stage=[pretrain]",
                         f"data.mixture=[{{root:'{act}'}},{{root:'{lerobot}',format:lerobot}}]")
    summary = train(cfg, tmp_path / "run")
    stage = summary["video"][0]
    assert stage["name"] == "pretrain" and stage["global_step"] == 2
