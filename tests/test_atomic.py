"""Atomic writes give files the permissions a plain write would, not the temp file's private 0600."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from vidar.atomic import atomic_path, write_json
from vidar.data.episode import Episode
from vidar.data.hdf5 import read_episode, write_episode
from vidar.video.io import write_mp4


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield 0o644
    os.umask(old)


def test_episodes_videos_and_json_get_the_umasks_mode_and_keep_an_existing_files(tmp_path, umask_022):
    episode = Episode(views={"top": np.zeros((3, 8, 8, 3), np.uint8)}, qpos=np.zeros((3, 14), np.float32),
                      action=np.zeros((3, 14), np.float32), instruction="x", embodiment="aloha", fps=10.0)
    written = [write_episode(tmp_path / "episode_0.hdf5", episode), write_json(tmp_path / "a.json", {"k": 1}),
               write_mp4(tmp_path / "v.mp4", np.zeros((2, 16, 16, 3), np.uint8), 10)]
    assert [mode(p) for p in written] == [umask_022] * 3
    assert read_episode(written[0]).action.shape == (3, 14)
    os.chmod(written[1], 0o640)  # overwriting keeps the file's own mode, as a plain write would
    write_json(written[1], {"k": 2})
    assert mode(written[1]) == 0o640 and sorted(os.listdir(tmp_path)) == ["a.json", "episode_0.hdf5", "v.mp4"]


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = tmp_path / "results.json"
    write_json(target, {"k": 1})
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash while writing")
    assert target.read_text() == '{\n  "k": 1\n}' and os.listdir(tmp_path) == ["results.json"]
