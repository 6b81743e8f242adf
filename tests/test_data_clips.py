"""Clip and frame datasets, mixture sampling, synthetic episodes and the datamodule."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from vidar.data.clips import ClipDataset, FrameDataset, clip_frame_indices, clip_frame_times
from vidar.data.datamodule import VideoDataModule
from vidar.embodiment import get_embodiment
from vidar.data.episode import Episode
from vidar.data.hdf5 import write_episode
from vidar.data.mixture import dataset_probabilities, mixture_sampler
from vidar.data.observation import build_prompt
from vidar.data.synthetic import (
    ensure_synthetic_dataset,
    make_synthetic_episode,
    render_views,
    synthetic_trajectory,
)
from vidar.errors import DataError

H, W = 6, 8


def indexed_episode(path, steps: int, instruction: str | None = "stack the blocks"):
    """An episode whose top view brightness and action[:, 0] both equal the step index."""
    top = np.broadcast_to(np.arange(steps, dtype=np.uint8)[:, None, None, None], (steps, 6, 8, 3)).copy()
    wrist = np.full((steps, 6, 8, 3), 200, np.uint8)
    action = np.zeros((steps, 14), np.float32)
    action[:, 0] = np.arange(steps)
    ep = Episode(
        views={"top": top, "left_wrist": wrist, "right_wrist": wrist},
        qpos=action - 1, action=action, instruction=instruction or "", fps=50.0,
    )
    return write_episode(path, ep, compress=False)


@pytest.fixture
def files(tmp_path):
    return [indexed_episode(tmp_path / f"episode_{i}.hdf5", 100) for i in range(2)]


def test_clip_item_shapes_range_and_content(files):
    ds = ClipDataset(files, num_frames=5, fps=10, height=H, width=W, samples_per_episode=3)
    assert len(ds) == 6
    item = ds[4]
    assert item["video"].shape == (5, 3, H, W) and item["video"].dtype == torch.float32
    assert item["video"].min() >= -1 and item["video"].max() <= 1
    assert item["prompt"] == build_prompt(get_embodiment("aloha"), "stack the blocks")
    assert item["actions"].shape == (5, 14) and item["qpos"].shape == (5, 14)
    idx = item["frame_indices"]
    assert idx.dtype == torch.int64
    assert torch.equal(torch.diff(idx), torch.full((4,), 5))
    assert torch.equal(item["actions"][:, 0], idx.float())
    assert torch.equal(item["qpos"][:, 0], idx.float() - 1)
    top = (item["video"][:, :, :4] + 1) * 127.5
    assert torch.allclose(top, idx.float()[:, None, None, None].expand_as(top), atol=0.01)
    assert torch.allclose(item["video"][:, :, 4:], torch.full_like(item["video"][:, :, 4:], 200 / 127.5 - 1))


def test_a_rate_the_stored_rate_does_not_divide_is_resampled_evenly(files):
    """50 Hz stored, 8 fps clips: frames at exact 1/8 s steps (blended), not nearest indices 6.25 steps apart."""
    ds = ClipDataset(files, num_frames=8, fps=8, height=H, width=W, random_start=False)
    item = ds[0]
    expected = clip_frame_times(8, 8.0) * 50.0  # stored positions 0, 6.25, 12.5, ...
    np.testing.assert_allclose(item["actions"][:, 0].numpy(), expected, atol=1e-5)
    top = ((item["video"][:, 0, 0, 0] + 1) * 127.5).numpy()  # the top view's pixel value is its stored index
    np.testing.assert_allclose(top, np.round(expected), atol=0.51)
    assert np.allclose(np.diff(expected), 6.25) and clip_frame_indices(100, 10.0, 8.0, 8).tolist() == [0, 1, 2, 3, 5, 6, 7, 8]


def test_random_starts_vary_and_fixed_starts_do_not(files):
    rand = ClipDataset(files, num_frames=4, fps=10, height=H, width=W)
    starts = {int(rand[0]["frame_indices"][0]) for _ in range(12)}
    assert len(starts) > 3 and max(starts) <= 100 - 16
    fixed = ClipDataset(files, num_frames=4, fps=10, height=H, width=W, samples_per_episode=3, random_start=False)
    assert torch.equal(fixed[1]["video"], fixed[1]["video"])
    assert [int(fixed[i]["frame_indices"][0]) for i in range(3)] == [0, 42, 84]
    uncached = ClipDataset(
        files, num_frames=4, fps=10, height=H, width=W, samples_per_episode=3, random_start=False, cache=False
    )
    assert torch.equal(uncached[2]["video"], fixed[2]["video"])


def test_short_episode_repeats_last_frame_and_logs_once(tmp_path, caplog):
    path = indexed_episode(tmp_path / "short.hdf5", 7)
    ds = ClipDataset([path], num_frames=4, fps=10, height=H, width=W, samples_per_episode=2)
    with caplog.at_level(logging.WARNING, logger="vidar.data.clips"):
        a, b = ds[0], ds[1]
    assert a["frame_indices"].tolist() == [0, 5, 6, 6] and torch.equal(a["video"], b["video"])
    assert torch.equal(a["actions"][:, 0], torch.tensor([0.0, 5.0, 6.0, 6.0]))
    assert sum("short.hdf5" in r.getMessage() for r in caplog.records) == 1


def test_dataset_errors(tmp_path):
    with pytest.raises(DataError, match="no episodes given"):
        ClipDataset([], num_frames=4, fps=10, height=H, width=W)
    path = indexed_episode(tmp_path / "a.hdf5", 10)
    with pytest.raises(DataError, match="num_frames"):
        ClipDataset([path], num_frames=0, fps=10, height=H, width=W)


def test_dataloader_collates_clips(files):
    ds = ClipDataset(files, num_frames=3, fps=10, height=H, width=W, samples_per_episode=2)
    batch = next(iter(DataLoader(ds, batch_size=3)))
    assert batch["video"].shape == (3, 3, 3, H, W) and batch["actions"].shape == (3, 3, 14)
    assert isinstance(batch["prompt"], list) and len(batch["prompt"]) == 3


def test_frame_dataset(files):
    ds = FrameDataset(files, height=H, width=W, stride=10)
    assert len(ds) == 20
    item = ds[13]
    assert item["frame"].shape == (3, H, W) and item["action"].shape == (14,) and item["qpos"].shape == (14,)
    assert item["action"][0] == 30
    assert torch.allclose(item["frame"][:, :4], torch.full((3, 4, W), 30 / 127.5 - 1), atol=1e-4)


def test_mixture_probabilities_and_sampler():
    sizes = [100, 300, 600]
    for weights, expected in ((None, [0.1, 0.3, 0.6]), ([1.0, 1.0, 2.0], [0.25, 0.25, 0.5])):
        np.testing.assert_allclose(dataset_probabilities(sizes, weights), expected)
        draws = torch.tensor(list(mixture_sampler(sizes, weights, num_samples=20000, seed=1)))
        which = torch.bucketize(draws, torch.tensor([100, 400]), right=True)
        freq = torch.bincount(which, minlength=3).double() / len(draws)
        assert torch.allclose(freq, torch.tensor(expected, dtype=torch.double), atol=0.02)
    inner = torch.tensor(list(mixture_sampler([2, 2], None, 4000)))
    assert torch.bincount(inner).min() > 850
    for bad in ([1.0, -1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 2.0]):
        with pytest.raises(DataError, match="weight"):
            dataset_probabilities(sizes, bad)


def test_synthetic_frames_follow_every_joint():
    qpos = synthetic_trajectory(3, 2)
    base = render_views(qpos)
    assert all(np.array_equal(base[k], v) for k, v in render_views(qpos).items())
    for j in range(14):
        moved = qpos.copy()
        moved[:, j] += 0.1 if j not in (6, 13) else -0.3 * np.sign(moved[:, j] - 0.5)
        assert any(not np.array_equal(base[k], v) for k, v in render_views(moved).items()), j
    ep = make_synthetic_episode(0, num_steps=20)
    np.testing.assert_array_equal(ep.action[:-1], ep.qpos[1:])
    assert ep.qpos[:, [6, 13]].min() >= 0 and ep.qpos[:, [6, 13]].max() <= 1
    assert not np.array_equal(ep.views["top"][0], ep.views["top"][10])
    restyled = make_synthetic_episode(0, 5, style=1).views["top"]
    assert not np.array_equal(restyled, make_synthetic_episode(0, 5).views["top"])


def test_synthetic_dataset_resumes(tmp_path):
    paths = ensure_synthetic_dataset(tmp_path / "sim", episodes=8, num_steps=100, seed=0, style=0, instruction="wave")
    assert [p.name for p in paths] == [f"episode_{i:04d}.hdf5" for i in range(8)]
    mtimes = [p.stat().st_mtime_ns for p in paths]
    paths[3].unlink()
    again = ensure_synthetic_dataset(tmp_path / "sim", episodes=8, num_steps=100, seed=0, style=0, instruction="wave")
    assert again == paths and all(p.exists() for p in paths)
    assert [p.stat().st_mtime_ns for i, p in enumerate(paths) if i != 3] == mtimes[:3] + mtimes[4:]


def test_datamodule_two_sources(tmp_path, caplog):
    ensure_synthetic_dataset(tmp_path / "a", episodes=3, num_steps=30, seed=0, style=0, instruction="wave")
    ensure_synthetic_dataset(tmp_path / "b", episodes=1, num_steps=30, seed=1, style=1, instruction="clap")
    dm = VideoDataModule(
        sources=[{"root": str(tmp_path / "a")}, {"root": str(tmp_path / "b"), "instruction": "ignored"}],
        num_frames=3, fps=10, height=12, width=16, batch_size=4, samples_per_episode=2,
    )
    dm.setup("fit")
    assert [len(d) for d in dm.train_sets] == [4, 2] and len(dm.val_set) == 2
    batch = next(iter(dm.train_dataloader()))
    assert batch["video"].shape == (4, 3, 3, 12, 16) and batch["actions"].shape == (4, 3, 14)
    assert batch["frame_indices"].shape == (4, 3) and len(batch["prompt"]) == 4
    val = next(iter(dm.val_dataloader()))
    assert torch.equal(val["frame_indices"], next(iter(dm.val_dataloader()))["frame_indices"])
    with caplog.at_level(logging.WARNING, logger="vidar.data.datamodule"):
        single = VideoDataModule([{"root": str(tmp_path / "b")}], 3, 10, 12, 16, batch_size=2)
        single.setup()
    assert [e.label for e in single.val_set.store.episodes] == [e.label for e in single.train_sets[0].store.episodes]
    assert any("one episode" in r.getMessage() for r in caplog.records)
    with pytest.raises(DataError, match="weight"):
        VideoDataModule([{"root": "a", "weight": 1.0}, {"root": "b"}], 3, 10, 12, 16, batch_size=2)
