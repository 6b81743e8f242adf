"""Reading LeRobot datasets: what LeRobot itself wrote, the layout's variants, lazy decoding, clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from torch.utils.data import DataLoader

import lerobot_fixtures as F
from vidar.data.clips import ClipDataset, FrameDataset
from vidar.data.formats import detect_format, open_episodes
from vidar.data.lerobot import video as lerobot_video
from vidar.errors import ConfigError, DataError

REFERENCE = Path(__file__).parent / "data" / "lerobot"
VIEWS = ("top", "left_wrist", "right_wrist")
SMALL = {"observation.images.cam_high": (48, 64), "observation.images.cam_left_wrist": (32, 32),
         "observation.images.cam_right_wrist": (32, 32)}


def reference_frame(episode: int, t: int) -> np.ndarray:
    """The picture make_dataset.py gave LeRobot (every camera the same; it wraps at 256)."""
    y, x, c = np.meshgrid(np.arange(48), np.arange(64), np.arange(3), indexing="ij")
    return (40 * episode + 3 * t + x + 2 * y + 60 * c) % 256


def wrapped_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute error, counting 255 vs 0 across the pattern's wrap as 1."""
    d = np.abs(a.astype(int) - b)
    return float(np.minimum(d, 256 - d).mean())


@pytest.mark.parametrize("name", ["v30_mixed_files", "v21_small_chunks"])
def test_datasets_written_by_lerobot_itself_read_back_exactly_and_frame_accurately(name):
    episodes = open_episodes(REFERENCE / name)
    assert detect_format(REFERENCE / name) == "lerobot"
    assert [e.meta()["num_steps"] for e in episodes] == [20, 13, 27]
    assert [e.meta()["instruction"] for e in episodes] == ["pick the cube", "insert the peg", "pick the cube"]
    for i, ref in enumerate(episodes):
        ep = ref.read()
        assert ep.fps == 50.0 and set(ep.views) == set(VIEWS)
        expected = np.stack([F.state_of(i, t) for t in range(ep.num_steps)])
        np.testing.assert_array_equal(ep.qpos, expected)
        np.testing.assert_array_equal(ep.action, expected + np.float32(0.5))
        for view in VIEWS:
            for t in range(ep.num_steps):
                errors = [wrapped_error(ep.views[view][t], reference_frame(i, s)) for s in range(ep.num_steps)]
                assert int(np.argmin(errors)) == t, (view, t)  # the frame of this step, not a neighbour
                assert errors[t] < 7.0


VARIANTS = {
    "v2.1": (F.write_v2, {}),
    "v2.0 hub-style": (F.write_v2, {"version": "v2.0", "motors": True, "next_done": True, "plain_lists": True}),
    "v2.1 several chunks h264": (F.write_v2, {"chunks_size": 2, "codec": "libx264"}),
    "v3.0 shared files, several chunks": (F.write_v3, {"episodes_per_file": 2, "chunks_size": 1}),
    "v3.0 unnamed task index, plain lists": (F.write_v3, {"task_index_name": None, "plain_lists": True, "motors": True,
                                                           "next_done": True}),
    "v3.0 h264": (F.write_v3, {"codec": "libx264"}),
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_layout_variants_read_back_exactly_and_within_compression_error(tmp_path, variant):
    write, kwargs = VARIANTS[variant]
    lengths = [20, 13, 27, 9]
    root = write(tmp_path / "ds", lengths, SMALL, **kwargs)
    episodes = open_episodes(root, "lerobot")
    assert [e.meta()["num_steps"] for e in episodes] == lengths
    for i, ref in enumerate(episodes):
        ep = ref.read()
        assert ep.instruction == F.TASKS[F.task_of(i)]
        assert ep.fps == 50.0
        t = np.arange(lengths[i])
        np.testing.assert_array_equal(ep.qpos, np.stack([F.state_of(i, s) for s in t]))
        np.testing.assert_array_equal(ep.action, np.stack([F.action_of(i, s) for s in t]))
        for c, (view, (h, w)) in enumerate(zip(VIEWS, SMALL.values())):
            truth = np.stack([F.frame_of(i, s, c, h, w) for s in t]).astype(int)
            assert np.abs(ep.views[view].astype(int) - truth).max() <= 8, view
        some = ref.read(frames=[5, 0, 7, 5])  # any order, repeats: the same frames as a whole read
        np.testing.assert_array_equal(some.views["top"], ep.views["top"][[5, 0, 7, 5]])
        np.testing.assert_array_equal(some.action, ep.action[[5, 0, 7, 5]])


def test_the_hub_sim_layout_one_top_camera_leaves_the_wrist_views_black(tmp_path):
    root = F.write_v2(tmp_path / "aloha_sim", [12], {"observation.images.top": (48, 64)}, version="v2.0", motors=True,
                      next_done=True)
    ep = open_episodes(root)[0].read()
    assert ep.views["top"].mean() > 50
    assert not ep.views["left_wrist"].any() and not ep.views["right_wrist"].any()
    assert ep.views["left_wrist"].shape == ep.views["top"].shape


def test_a_camera_map_feeds_views_from_any_key_and_rejects_unknown_views(tmp_path):
    root = F.write_v3(tmp_path / "ds", [8], {"observation.images.front": (32, 32), "observation.images.wrist": (32, 32)})
    with pytest.raises(DataError, match=r"none of the stored cameras.*data.cameras"):
        open_episodes(root, embodiment="aloha")[0].read()
    assert open_episodes(root)[0].embodiment().camera_names == ("front", "wrist")  # auto: the dataset's own cameras
    mapped = open_episodes(root, cameras={"top": "observation.images.front", "left_wrist": ["missing", "wrist"]},
                           embodiment="aloha")[0]
    ep = mapped.read()
    truth = np.stack([F.frame_of(0, t, 1, 32, 32) for t in range(8)]).astype(int)
    assert np.abs(ep.views["left_wrist"].astype(int) - truth).max() <= 8  # `wrist` was camera 1
    assert not ep.views["right_wrist"].any()
    with pytest.raises(DataError, match="views \\['gripper_cam'\\].*top, left_wrist, right_wrist"):
        open_episodes(root, cameras={"gripper_cam": "observation.images.wrist"}, embodiment="aloha")


def test_only_the_frames_a_clip_needs_are_decoded(tmp_path, monkeypatch):
    root = F.write_v3(tmp_path / "ds", [60, 60, 60], SMALL, episodes_per_file=3)
    decoded = []
    original = lerobot_video.VideoReader._next

    def counting(self):
        step = original(self)
        if step is not None:
            decoded.append((self.path.name, round(step[0] * 50)))
        return step

    monkeypatch.setattr(lerobot_video.VideoReader, "_next", counting)
    episode = open_episodes(root)[2]  # frames 120-179 of each shared video file
    frames = episode.read_views(["observation.images.cam_high"], np.array([30, 35, 40, 45]))
    assert frames["observation.images.cam_high"].shape == (4, 48, 64, 3)
    # keyframes every 2 frames: at most one frame before each wanted one, never the 120 before the episode
    assert len(decoded) <= 8 and min(f for _, f in decoded) >= 149
    truth = np.stack([F.frame_of(2, t, 0, 48, 64) for t in (30, 35, 40, 45)]).astype(int)
    assert np.abs(frames["observation.images.cam_high"].astype(int) - truth).max() <= 8


def test_clips_from_lerobot_episodes_match_a_direct_read_and_load_in_worker_processes(tmp_path):
    root = F.write_v3(tmp_path / "ds", [40, 31], SMALL, episodes_per_file=2)
    episodes = open_episodes(root)
    clips = ClipDataset(episodes, num_frames=4, fps=10, height=72, width=64, random_start=False, samples_per_episode=2)
    item = clips[1]  # episode 0, the last start: 50 Hz stored, every 5th step
    start = clips.start_of(1)
    direct = episodes[0].read(frames=[start + 5 * k for k in range(4)])
    np.testing.assert_array_equal(item["actions"].numpy(), direct.action)
    assert item["video"].shape == (4, 3, 72, 64) and item["prompt"].endswith("pick the cube")
    assert clips[2]["clip_key"] != clips[0]["clip_key"]
    loader = DataLoader(clips, batch_size=2, num_workers=2)
    batches = list(loader)
    assert sum(len(b["prompt"]) for b in batches) == 4
    torch.testing.assert_close(batches[0]["video"][1], item["video"])
    frames = FrameDataset(episodes, height=72, width=64, stride=10)
    assert len(frames) == 4 + 4 and frames[5]["action"].tolist() == F.action_of(1, 10).tolist()


def test_auto_format_tells_the_formats_apart(tmp_path):
    F.write_v3(tmp_path / "lr", [5], SMALL)
    assert detect_format(tmp_path / "lr") == "lerobot"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no ACT HDF5 files .* no LeRobot dataset"):
        detect_format(tmp_path / "empty")
    with pytest.raises(ConfigError, match="parquet"):
        open_episodes(tmp_path / "lr", format="parquet")


# ---- bad input: each error names the file and the fix --------------------------------------------------


def _edit_info(root: Path, change) -> None:
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    change(info)
    path.write_text(json.dumps(info))


def test_an_unknown_codebase_version_is_refused_naming_info_json(tmp_path):
    root = F.write_v2(tmp_path / "old", [5], SMALL)
    _edit_info(root, lambda info: info.update(codebase_version="v1.6"))
    with pytest.raises(DataError, match=r"old/meta/info.json: LeRobot codebase version 'v1.6' is not supported"):
        open_episodes(root)
    (root / "meta/info.json").write_text("{not json")
    with pytest.raises(DataError, match="info.json: not readable JSON"):
        open_episodes(root)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_a_missing_video_of_a_declared_camera_names_the_file(tmp_path, version):
    root = (F.write_v2 if version == "v2.1" else F.write_v3)(tmp_path / "ds", [5, 6], SMALL)
    video = sorted(root.glob("videos/**/*cam_left_wrist*/**/*.mp4") if version == "v3.0"
                   else root.glob("videos/*/observation.images.cam_left_wrist/*.mp4"))[-1]
    video.unlink()
    with pytest.raises(DataError, match=rf"{video.name} does not exist: .*declares camera `observation.images.cam_left_wrist`"):
        open_episodes(root)


def test_a_parquet_that_disagrees_with_info_json_names_the_parquet(tmp_path):
    root = F.write_v3(tmp_path / "ds", [5], SMALL)
    _edit_info(root, lambda info: info["features"].update({"observation.effort": {"dtype": "float32", "shape": [14]}}))
    with pytest.raises(DataError, match=r"file-000.parquet: has no column `observation.effort`.*disagree"):
        open_episodes(root)
    root = F.write_v3(tmp_path / "ds2", [5], SMALL)
    _edit_info(root, lambda info: info["features"]["action"].update(shape=[16]))
    with pytest.raises(DataError, match=r"file-000.parquet: column `action` holds 14 entries per row but .* \[16\]"):
        open_episodes(root)
    root = F.write_v2(tmp_path / "ds3", [5], SMALL, plain_lists=True)
    _edit_info(root, lambda info: info["features"]["action"].update(shape=[16]))
    with pytest.raises(DataError, match=r"episode_000000.parquet: column `action` has rows of 14 entries .* 16"):
        open_episodes(root)[0].read()


def test_an_episode_index_out_of_range_names_info_json(tmp_path):
    root = F.write_v3(tmp_path / "ds", [5, 6, 7], SMALL)
    assert [e.meta()["num_steps"] for e in open_episodes(root, episodes=[2, 0])] == [7, 5]
    with pytest.raises(DataError, match=r"episode indices \[3\] are out of range: .*info.json declares 3 episodes \(0-2\)"):
        open_episodes(root, episodes=[0, 3])


def test_a_video_shorter_than_its_episode_is_an_error_naming_the_video(tmp_path):
    # v3.0: the episode table says so; found when the dataset is opened
    root = F.write_v3(tmp_path / "v3", [10, 12], SMALL, episodes_per_file=2)
    table = pq.read_table(root / "meta/episodes/chunk-000/file-001.parquet")
    column = "videos/observation.images.cam_high/to_timestamp"
    short = pa.array([table.column(column)[0].as_py() - 3 / 50])
    pq.write_table(table.set_column(table.schema.get_field_index(column), column, short),
                   root / "meta/episodes/chunk-000/file-001.parquet")
    with pytest.raises(DataError, match=r"cam_high/chunk-000/file-000.mp4: episode 1 spans 0.180 s.*shorter than its episode"):
        open_episodes(root)
    # v2.1: nothing records the video's length; found when the missing frames are decoded
    root = F.write_v2(tmp_path / "v2", [10], SMALL)
    video = root / "videos/chunk-000/observation.images.cam_high/episode_000000.mp4"
    shutil.copy(F.write_v2(tmp_path / "v2short", [6], SMALL) / "videos/chunk-000/observation.images.cam_high/episode_000000.mp4", video)
    episode = open_episodes(root)[0]
    assert episode.read(frames=[0, 5]).num_steps == 2
    with pytest.raises(DataError, match=r"episode_000000.mp4: the video holds frames up to 0.100 s but a frame at 0.160 s"):
        episode.read(frames=[8])


def test_corrupt_parquet_and_missing_metadata_are_errors_naming_the_file(tmp_path):
    root = F.write_v3(tmp_path / "ds", [5], SMALL)
    (root / "data/chunk-000/file-000.parquet").write_bytes(b"PAR1 garbage")
    with pytest.raises(DataError, match="file-000.parquet: not a readable parquet file"):
        open_episodes(root)
    root = F.write_v3(tmp_path / "ds2", [5], SMALL)
    (root / "meta/tasks.parquet").unlink()
    with pytest.raises(DataError, match="tasks.parquet does not exist"):
        open_episodes(root)
    root = F.write_v2(tmp_path / "ds3", [5, 5], SMALL)
    (root / "meta/episodes.jsonl").write_text('{"episode_index": 0, "tasks": ["a"], "length": 5}\n')
    with pytest.raises(DataError, match="declares 2 episodes but the episode metadata lists 1"):
        open_episodes(root)


def test_commands_find_lerobot_target_episodes_and_their_camera_size(tmp_path):
    from omegaconf import OmegaConf

    from vidar.commands.generate import conditioning_episode
    from vidar.data.sources import camera_size

    root = F.write_v3(tmp_path / "ds", [5, 7], SMALL)
    data = OmegaConf.create({"root": str(root), "format": "auto", "generate": {"kind": "sim", "episodes": 2},
                             "embodiment": "aloha", "cameras": None, "episodes": None, "instruction": None})
    assert camera_size(data) == (48, 64)  # what the policy renders the simulator at
    episode = conditioning_episode(1, data)  # `generate episode=1`; `generate` never writes into a LeRobot folder
    assert episode.label.endswith("episode 1") and episode.read(frames=[0]).instruction == "insert the peg"
    assert sorted(p.name for p in root.iterdir()) == ["data", "meta", "videos"]
    with pytest.raises(ConfigError, match=r"episode=2 is out of range: .* 2 episodes"):
        conditioning_episode(2, data)
