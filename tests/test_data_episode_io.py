"""Episode, embodiment, ACT-HDF5 io and the unified observation space."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from vidar.embodiment import get_embodiment
from vidar.data.episode import Episode
from vidar.data.hdf5 import list_episodes, read_episode, read_episode_meta, write_episode
from vidar.data.observation import aggregate, build_prompt, layout
from vidar.errors import DataError

ALOHA = get_embodiment("aloha")
CAMS = ("top", "left_wrist", "right_wrist")


def make_episode(steps: int = 6, h: int = 8, w: int = 10, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    views = {c: rng.integers(0, 256, (steps, h, w, 3), dtype=np.uint8) for c in CAMS}
    return Episode(
        views=views,
        qpos=rng.normal(size=(steps, 14)).astype(np.float32),
        action=rng.normal(size=(steps, 14)).astype(np.float32),
        instruction="fold the towel",
        fps=25.0,
        qvel=rng.normal(size=(steps, 14)).astype(np.float32),
    )


def write_act_file(path, steps: int = 5, cams=("top",), with_action: bool = True, qpos_steps: int | None = None):
    """A file as ACT's own sim recorder writes it: no vidar attributes."""
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        obs = f.create_group("observations")
        images = obs.create_group("images")
        for i, cam in enumerate(cams):
            images.create_dataset(cam, data=np.full((steps, 6, 8, 3), 40 + i, np.uint8), chunks=(1, 6, 8, 3))
        obs.create_dataset("qpos", data=np.ones((qpos_steps or steps, 14)))
        obs.create_dataset("qvel", data=np.zeros((steps, 14)))
        if with_action:
            f.create_dataset("action", data=np.arange(steps * 14, dtype=np.float64).reshape(steps, 14))
    return path


@pytest.mark.parametrize("compress", [True, False])
def test_hdf5_round_trip(tmp_path, compress):
    ep = make_episode()
    path = write_episode(tmp_path / "ep.hdf5", ep, compress=compress)
    back = read_episode(path)
    for cam in CAMS:
        np.testing.assert_array_equal(back.views[cam], ep.views[cam])
    np.testing.assert_array_equal(back.qpos, ep.qpos)
    np.testing.assert_array_equal(back.action, ep.action)
    np.testing.assert_array_equal(back.qvel, ep.qvel)
    assert (back.instruction, back.embodiment, back.fps, back.num_steps) == ("fold the towel", "aloha", 25.0, 6)
    with h5py.File(path) as f:
        assert bool(f.attrs["sim"]) is True
        assert f["/observations/images/top"].chunks == (1, 8, 10, 3)
        assert f["/observations/images/top"].compression == ("gzip" if compress else None)
        assert f["/action"].dtype == np.float32
    assert [p.name for p in tmp_path.iterdir()] == ["ep.hdf5"]


def test_write_without_qvel_stores_zeros_for_act_but_reads_none_and_rejects_bad_episode(tmp_path):
    ep = make_episode()
    ep.qvel = None
    path = write_episode(tmp_path / "a.hdf5", ep)
    with h5py.File(path) as f:  # ACT's loader reads /observations/qvel beside qpos
        np.testing.assert_array_equal(f["/observations/qvel"][:], np.zeros((6, 14), np.float32))
    assert read_episode(path).qvel is None  # zeros are a stand-in, not recorded velocities
    bad = make_episode()
    bad.qpos = bad.qpos.astype(np.float64)
    with pytest.raises(DataError, match="qpos"):
        write_episode(tmp_path / "b.hdf5", bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.hdf5"]


def test_episode_validate_catches_inconsistencies():
    ep = make_episode()
    ep.views["top"] = ep.views["top"][:-1]
    with pytest.raises(DataError, match="top"):
        ep.validate()
    ep = make_episode()
    ep.action = ep.action[:, :7].copy()
    with pytest.raises(DataError, match="action"):
        ep.validate()


def test_read_frames_subset(tmp_path):
    ep = make_episode()
    path = write_episode(tmp_path / "ep.hdf5", ep)
    sub = read_episode(path, frames=[4, 1, 1])
    np.testing.assert_array_equal(sub.views["left_wrist"], ep.views["left_wrist"][[4, 1, 1]])
    np.testing.assert_array_equal(sub.action, ep.action[[4, 1, 1]])
    with pytest.raises(DataError, match="frames"):
        read_episode(path, frames=[6])


def test_act_file_with_one_camera_and_no_instruction(tmp_path):
    path = write_act_file(tmp_path / "episode_0.hdf5")
    ep = read_episode(path, instruction="insert the peg")
    assert ep.instruction == "insert the peg" and ep.fps == 50.0 and ep.embodiment == "aloha"
    assert list(ep.views) == list(CAMS)
    assert (ep.views["top"] == 40).all()
    for cam in ("left_wrist", "right_wrist"):
        assert ep.views[cam].shape == (5, 6, 8, 3) and not ep.views[cam].any()
    assert ep.action.dtype == np.float32 and ep.action[1, 0] == 14
    with pytest.raises(DataError, match="instruction") as err:
        read_episode(path)
    assert "episode_0.hdf5" in str(err.value) and "data.instruction" in str(err.value)
    meta = read_episode_meta(path)
    assert meta == {"num_steps": 5, "cameras": ["top"], "image_shapes": {"top": (5, 6, 8, 3)}, "instruction": None,
                    "fps": 50.0, "embodiment": "aloha", "sim": True, "state_dim": 14,
                    "action_dim": 14}


def test_real_aloha_camera_names_are_aliases(tmp_path):
    path = write_act_file(tmp_path / "real.hdf5", cams=("cam_high", "cam_left_wrist", "cam_low"))
    ep = read_episode(path, instruction="x")
    assert (ep.views["top"] == 40).all() and (ep.views["left_wrist"] == 41).all()
    assert not ep.views["right_wrist"].any()


def test_truncated_file_is_a_data_error(tmp_path):
    path = write_episode(tmp_path / "cut.hdf5", make_episode(steps=20, h=16, w=16), compress=False)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    for reader in (read_episode, read_episode_meta):
        with pytest.raises(DataError, match="cut.hdf5"):
            reader(path)


def test_missing_and_inconsistent_fields(tmp_path):
    with pytest.raises(DataError, match="/action") as err:
        read_episode(write_act_file(tmp_path / "noact.hdf5", with_action=False), instruction="x")
    assert "noact.hdf5" in str(err.value)
    with pytest.raises(DataError, match="/observations/images"):
        read_episode(write_act_file(tmp_path / "noimg.hdf5", cams=()), instruction="x")
    with pytest.raises(DataError, match="/observations/qpos"):
        read_episode(write_act_file(tmp_path / "short.hdf5", qpos_steps=4), instruction="x")
    with pytest.raises(DataError, match="does not exist"):
        read_episode(tmp_path / "nope.hdf5")


def test_list_episodes(tmp_path):
    with pytest.raises(DataError, match="does not exist.*collect"):
        list_episodes(tmp_path / "missing")
    with pytest.raises(DataError, match="no \\*.hdf5"):
        list_episodes(tmp_path)
    for i in (10, 2, 1):
        write_act_file(tmp_path / f"episode_{i}.hdf5")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in list_episodes(tmp_path)] == ["episode_1.hdf5", "episode_2.hdf5", "episode_10.hdf5"]


def test_embodiment_spec():
    assert ALOHA.action_dim == 14 and ALOHA.gripper_indices == (6, 13)
    assert ALOHA.action_names[0] == "left_waist" and ALOHA.action_names[13] == "right_gripper"
    assert [c.name for c in ALOHA.cameras] == list(CAMS)
    with pytest.raises(DataError, match="aloha"):
        get_embodiment("franka")


def solid(colour, h, w, steps=None):
    shape = (h, w, 3) if steps is None else (steps, h, w, 3)
    return np.broadcast_to(np.array(colour, np.uint8), shape).copy()


def test_aggregate_layout_and_missing_view():
    views = {
        "top": solid((255, 0, 0), 48, 64),
        "left_wrist": solid((0, 255, 0), 30, 40),
        "right_wrist": solid((0, 0, 255), 12, 16),
    }
    out = aggregate(views, ALOHA, 72, 64)
    assert out.shape == (72, 64, 3) and out.dtype == np.uint8
    assert (out[:48] == (255, 0, 0)).all()
    assert (out[48:, :32] == (0, 255, 0)).all()
    assert (out[48:, 32:] == (0, 0, 255)).all()
    del views["right_wrist"]
    stack = aggregate({k: np.stack([v, v]) for k, v in views.items()}, ALOHA, 72, 64)
    assert stack.shape == (2, 72, 64, 3)
    assert (stack[:, 48:, 32:] == 0).all() and (stack[:, 48:, :32] == (0, 255, 0)).all()
    full = {"top": (0, 480, 0, 640), "left_wrist": (480, 720, 0, 320), "right_wrist": (480, 720, 320, 640)}
    assert layout(ALOHA, 720, 640) == full


def test_aggregate_uses_an_antialiased_resampler():
    lines = np.zeros((64, 64, 3), np.uint8)
    lines[:, ::4] = 255
    out = aggregate({"top": lines}, ALOHA, 24, 16)
    assert np.abs(out[:16, 1:-1].astype(int) - 64).max() <= 8


def test_aggregate_rejects_bad_sizes_and_names():
    views = {"top": solid((1, 2, 3), 6, 8)}
    with pytest.raises(DataError, match="divisible by 3"):
        aggregate(views, ALOHA, 70, 64)
    with pytest.raises(DataError, match="divisible"):
        aggregate(views, ALOHA, 72, 63)
    with pytest.raises(DataError, match="cam_low"):
        aggregate({"cam_low": views["top"]}, ALOHA, 72, 64)


def test_prompt_matches_paper_template():
    assert build_prompt(ALOHA, "pick up the cup") == (
        "The whole scene is in a realistic, industrial art style with three views: a fixed rear camera, "
        "a movable left arm camera, and a movable right arm camera. The aloha robot is currently performing "
        "the following task: pick up the cup"
    )
