"""`python -m vidar collect`: readable ACT-layout episodes, resuming, failed seeds skipped and counted."""

from __future__ import annotations

import json

import h5py
import lightning  # noqa: F401  (before MuJoCo's GL: see vidar/commands/collect.py)
import numpy as np
import pytest

from vidar.data.episode import Episode
from vidar.data.hdf5 import list_episodes, read_episode
from vidar.errors import ConfigError, DataError
from vidar.sim import experts
from vidar.sim.collect import collect_episodes
from vidar.sim.env import CAMERAS, TASKS

SMALL = dict(height=24, width=32)


def test_collected_episodes_read_back_and_a_rerun_resumes_without_rewriting(tmp_path, monkeypatch):
    out = tmp_path / "demos"
    summary = collect_episodes("transfer_cube", out, episodes=1, seed=0, frame_stride=10, progress=False, **SMALL)
    assert summary["episodes"] == 1 and summary["complete"] and summary["failures"] == 0
    files = list_episodes(out)
    assert [f.name for f in files] == ["episode_0000.hdf5"]
    episode = read_episode(files[0])
    assert set(episode.views) == set(CAMERAS)
    assert all(v.shape[1:] == (24, 32, 3) for v in episode.views.values())
    assert episode.instruction == TASKS["transfer_cube"]
    assert episode.fps == pytest.approx(5.0) and episode.action.shape[1] == 14
    assert episode.views["top"].std() > 0  # a rendered scene, not a blank frame
    with h5py.File(files[0]) as f:
        assert f.attrs["sim"] and int(f.attrs["seed"]) == 0 and f.attrs["task"] == "transfer_cube"
    on_disk = json.loads((out / "collect.json").read_text())
    assert on_disk["seeds"] == {"0": 0} and on_disk["fps"] == pytest.approx(5.0) and on_disk["wall_time_s"] > 0

    stamp = files[0].stat().st_mtime_ns

    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished episode was recorded again")

    monkeypatch.setattr(experts, "record_expert_episode", must_not_run)
    again = collect_episodes("transfer_cube", out, episodes=1, seed=0, frame_stride=10, progress=False, **SMALL)
    assert again["episodes"] == 1 and again["seeds"] == {"0": 0} and len(again["runs"]) == 1
    assert json.loads((out / "collect.json").read_text())["runs"] == on_disk["runs"]  # a call with nothing to do logs no run
    assert files[0].stat().st_mtime_ns == stamp


def fake_recorder(failing: set[int], calls: list[int]):
    """A stand-in for the simulator's recorder: a tiny episode per seed, failing for the seeds in `failing`."""

    def record(task, seed, split="clean", height=120, width=160, frame_stride=1, instruction=None):
        calls.append(seed)
        rng = np.random.default_rng(seed)
        views = {c: rng.integers(0, 255, (3, height, width, 3), dtype=np.uint8) for c in CAMERAS}
        qpos = np.full((3, 14), seed, dtype=np.float32)
        episode = Episode(views, qpos, qpos.copy(), instruction or TASKS[task], fps=50.0 / frame_stride)
        return episode, seed not in failing

    return record


def test_a_failed_seed_is_counted_not_saved_and_the_next_seed_is_used(tmp_path, monkeypatch):
    calls: list[int] = []
    monkeypatch.setattr(experts, "record_expert_episode", fake_recorder({11}, calls))
    out = tmp_path / "demos"
    summary = collect_episodes("insertion", out, episodes=3, seed=10, instruction="put the peg in", progress=False,
                               **SMALL)
    assert calls == [10, 11, 12, 13]
    assert summary["seeds"] == {"0": 10, "1": 12, "2": 13}
    assert summary["failed_seeds"] == [11] and summary["failures"] == 1
    seeds = [float(read_episode(p).qpos[0, 0]) for p in list_episodes(out)]
    assert seeds == [10, 12, 13]
    assert read_episode(list_episodes(out)[0]).instruction == "put the peg in"

    # asking for more goes on after the last seed tried, and keeps the failure record
    calls.clear()
    more = collect_episodes("insertion", out, episodes=4, seed=10, instruction="put the peg in", progress=False,
                            **SMALL)
    assert calls == [14] and more["seeds"]["3"] == 14 and more["failed_seeds"] == [11]


def test_too_many_failures_in_a_row_stop_with_a_clear_error_and_keep_what_was_done(tmp_path, monkeypatch):
    monkeypatch.setattr(experts, "record_expert_episode", fake_recorder({1, 2}, []))
    with pytest.raises(DataError, match="failed on 2 seeds in a row"):
        collect_episodes("transfer_cube", tmp_path, episodes=3, seed=0, max_attempts=2, progress=False, **SMALL)
    assert [p.name for p in list_episodes(tmp_path)] == ["episode_0000.hdf5"]
    assert json.loads((tmp_path / "collect.json").read_text())["failed_seeds"] == [1, 2]


def test_other_settings_in_the_same_folder_and_unknown_names_are_config_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(experts, "record_expert_episode", fake_recorder(set(), []))
    collect_episodes("transfer_cube", tmp_path, episodes=1, progress=False, **SMALL)
    with pytest.raises(ConfigError, match="other settings: height=24"):
        collect_episodes("transfer_cube", tmp_path, episodes=2, height=48, width=32, progress=False)
    with pytest.raises(ConfigError, match="unknown task 'nope'; choose one of: transfer_cube, insertion"):
        collect_episodes("nope", tmp_path / "x", episodes=1)
    with pytest.raises(ConfigError, match="unknown split 'dusk'; choose one of: clean"):
        collect_episodes("transfer_cube", tmp_path / "x", split="dusk", episodes=1)


def test_an_interrupted_collection_keeps_its_episodes_and_resumes_with_the_next_seed(tmp_path, monkeypatch):
    calls: list[int] = []
    record = fake_recorder(set(), calls)

    def interrupted(task, seed, **kwargs):
        if seed == 2:
            raise KeyboardInterrupt
        return record(task, seed, **kwargs)

    monkeypatch.setattr(experts, "record_expert_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect_episodes("transfer_cube", tmp_path, episodes=4, progress=False, **SMALL)
    (tmp_path / ".episode_0002.abc.part").write_bytes(b"half a file")  # what a killed write leaves
    assert json.loads((tmp_path / "collect.json").read_text())["complete"] is False
    monkeypatch.setattr(experts, "record_expert_episode", record)
    calls.clear()
    summary = collect_episodes("transfer_cube", tmp_path, episodes=4, progress=False, **SMALL)
    assert calls == [2, 3] and summary["complete"] and summary["seeds"] == {"0": 0, "1": 1, "2": 2, "3": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "collect.json", "episode_0000.hdf5", "episode_0001.hdf5", "episode_0002.hdf5", "episode_0003.hdf5"]
