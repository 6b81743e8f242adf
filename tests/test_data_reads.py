"""The datasets read only the frames an item needs from the HDF5 files; the optional episode cache stays bounded."""

from __future__ import annotations

import io
import logging

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from vidar.data.clips import ClipDataset, FrameDataset, blend_frames, clip_positions
from vidar.data.datamodule import VideoDataModule
from vidar.data.episode import Episode
from vidar.data.hdf5 import IMAGES, read_episode, write_episode
from vidar.errors import ConfigError

H, W = 6, 8
STEPS = 60
CAMS = ("top", "left_wrist", "right_wrist")
FRAME_BYTES = H * W * 3


def episode(steps: int = STEPS, seed: int = 0) -> Episode:
    """Random views (so any wrong row shows) and action[:, 0] = the step index."""
    rng = np.random.default_rng(seed)
    action = rng.normal(size=(steps, 14)).astype(np.float32)
    action[:, 0] = np.arange(steps)
    return Episode(
        views={c: rng.integers(0, 256, (steps, 6, 8, 3), dtype=np.uint8) for c in CAMS},
        qpos=action - 1, action=action, instruction="stack the blocks", fps=50.0,
    )


@pytest.fixture
def files(tmp_path):
    return [write_episode(tmp_path / f"episode_{i}.hdf5", episode(seed=i)) for i in range(3)]


@pytest.fixture
def image_reads(monkeypatch):
    """Every read of a camera dataset, as (camera, rows read): h5py.Dataset.__getitem__ wrapped to count."""
    reads: list[tuple[str, list[int]]] = []
    original = h5py.Dataset.__getitem__

    def counted(self, selection, *args, **kwargs):
        if self.name.startswith(IMAGES + "/"):
            first = selection[0] if isinstance(selection, tuple) else selection
            steps = self.shape[0]
            if isinstance(first, slice):
                rows = list(range(*first.indices(steps)))
            elif first is Ellipsis:
                rows = list(range(steps))
            else:
                rows = np.atleast_1d(np.asarray(first)).tolist()
            reads.append((self.name.rsplit("/", 1)[-1], rows))
        return original(self, selection, *args, **kwargs)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", counted)
    return reads


def rows_by_camera(reads: list[tuple[str, list[int]]]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for cam, rows in reads:
        out.setdefault(cam, []).extend(rows)
    return out


def test_written_image_datasets_hold_one_frame_per_chunk(files):
    """So a one-frame read decompresses that frame only, not the camera's whole dataset."""
    with h5py.File(files[0]) as f:
        for cam in CAMS:
            assert f[f"{IMAGES}/{cam}"].chunks == (1, 6, 8, 3)
            assert f[f"{IMAGES}/{cam}"].compression == "gzip"


def test_a_clip_reads_only_its_frames(files, image_reads):
    """50 Hz stored, 10 fps clips of 4: the 4 stored frames of each clip per camera, not the 60-step episode."""
    ds = ClipDataset(files, num_frames=4, fps=10, height=H, width=W, samples_per_episode=2)
    for index in (0, 3, 5):
        image_reads.clear()
        item = ds[index]
        frames = item["frame_indices"].tolist()
        assert len(frames) == 4 and frames[1] - frames[0] == 5
        assert rows_by_camera(image_reads) == {cam: frames for cam in CAMS}
        assert torch.equal(item["actions"][:, 0], item["frame_indices"].float())


def test_a_blended_clip_reads_only_the_frames_it_blends(files, image_reads):
    """8 fps from 50 Hz: positions 0, 6.25, 12.5, 18.75 need 0, 6, 7, 12, 13, 18, 19 and nothing else."""
    ds = ClipDataset(files, num_frames=4, fps=8, height=H, width=W, random_start=False)
    item = ds[0]
    assert rows_by_camera(image_reads) == {cam: [0, 6, 7, 12, 13, 18, 19] for cam in CAMS}
    np.testing.assert_allclose(item["actions"][:, 0].numpy(), [0, 6.25, 12.5, 18.75], atol=1e-5)
    positions = clip_positions(STEPS, 50.0, 8.0, 4)
    assert blend_frames(positions, np.floor(positions).astype(np.int64), STEPS).tolist() == [0, 6, 7, 12, 13, 18, 19]


def test_a_frame_item_reads_one_frame(files, image_reads):
    ds = FrameDataset(files, height=H, width=W, stride=7)
    item = ds[4]
    assert rows_by_camera(image_reads) == {cam: [28] for cam in CAMS}
    assert item["action"][0] == 28


def test_jpeg_rows_are_read_and_decoded_per_frame(tmp_path, image_reads):
    """ALOHA's compressed recorder: zero-padded JPEG buffers [T, L], one row per chunk."""
    ep = episode(steps=12)
    encoded = {}
    for cam, view in ep.views.items():
        buffers = []
        for frame in view:
            out = io.BytesIO()
            Image.fromarray(frame).save(out, format="JPEG", quality=90)
            buffers.append(np.frombuffer(out.getvalue(), np.uint8))
        size = max(len(b) for b in buffers)
        encoded[cam] = np.stack([np.pad(b, (0, size - len(b))) for b in buffers])
    path = tmp_path / "jpeg.hdf5"
    with h5py.File(path, "w") as f:
        f.attrs["compress"] = True
        f.attrs["instruction"] = "stack the blocks"
        for cam, rows in encoded.items():
            f.create_dataset(f"{IMAGES}/{cam}", data=rows, chunks=(1, rows.shape[1]))
        f.create_dataset("/observations/qpos", data=ep.qpos)
        f.create_dataset("/action", data=ep.action)
    back = read_episode(path, frames=[9, 2, 9])
    assert rows_by_camera(image_reads) == {cam: [2, 9] for cam in CAMS}
    for cam, rows in encoded.items():
        whole = np.stack([np.asarray(Image.open(io.BytesIO(rows[t].tobytes())).convert("RGB")) for t in (9, 2, 9)])
        np.testing.assert_array_equal(back.views[cam], whole)
    np.testing.assert_array_equal(back.action[:, 0], [9, 2, 9])


@pytest.mark.parametrize("fps", [10, 8])
def test_cached_and_uncached_clips_are_identical(files, fps):
    kwargs = {"num_frames": 5, "fps": fps, "height": H, "width": W, "samples_per_episode": 4, "random_start": False}
    direct = ClipDataset(files, **kwargs)
    cached = ClipDataset(files, **kwargs, episode_cache_mb=1.0)
    legacy = ClipDataset(files, **kwargs, cache=False)
    for index in range(len(direct)):
        a, b, c = direct[index], cached[index], legacy[index]
        for key in ("video", "actions", "qpos", "frame_indices"):
            assert torch.equal(a[key], b[key]) and torch.equal(a[key], c[key]), (index, key)
        assert a["prompt"] == b["prompt"] and a["clip_key"] == b["clip_key"]
    assert cached.store.cached_episodes == [0, 1, 2] and not direct.store.cached_episodes
    frames = FrameDataset(files, height=H, width=W, stride=5)
    frames_cached = FrameDataset(files, height=H, width=W, stride=5, episode_cache_mb=1.0)
    for index in range(0, len(frames), 7):
        assert all(torch.equal(frames[index][k], frames_cached[index][k]) for k in ("frame", "action", "qpos"))


def test_the_episode_cache_never_exceeds_its_budget(files, image_reads):
    """A budget of two episodes keeps the two most recently used (not the first two in); those are not read again."""
    episode_bytes = STEPS * (FRAME_BYTES + 2 * 14 * 4)
    budget_mb = 2.5 * episode_bytes / 2**20
    ds = ClipDataset(files, num_frames=4, fps=10, height=H, width=W, samples_per_episode=2, episode_cache_mb=budget_mb)
    store = ds.store
    for index in (0, 2, 1, 4):  # files 0, 1, 0, 2
        ds[index]
        assert store.cached_bytes <= store.cache_bytes and len(store.cached_episodes) <= 2
        assert store.cached_bytes == sum(
            sum(a.nbytes for a in store._cached[i][:3]) for i in store.cached_episodes
        )
    assert store.cached_episodes == [0, 2]  # file 1 was used least recently when file 2 came in
    image_reads.clear()
    ds[1], ds[5]  # files 0 and 2: served from memory
    assert image_reads == []


def test_an_episode_bigger_than_the_budget_is_read_per_item(files, image_reads, caplog):
    ds = ClipDataset(files, num_frames=4, fps=10, height=H, width=W, random_start=False, episode_cache_mb=1e-3)
    with caplog.at_level(logging.WARNING, logger="vidar.data.clips"):
        ds[0], ds[1]
    assert ds.store.cached_episodes == [] and ds.store.cached_bytes == 0
    assert rows_by_camera(image_reads) == {cam: [0, 5, 10, 15, 0, 5, 10, 15] for cam in CAMS}
    assert sum("episode_cache_mb" in r.getMessage() for r in caplog.records) == 1


def test_the_old_unbounded_cache_and_bad_budgets_are_refused(files, tmp_path):
    with pytest.raises(ConfigError, match="episode_cache_mb"):
        ClipDataset(files, num_frames=4, fps=10, height=H, width=W, cache=True)
    with pytest.raises(ConfigError, match="episode_cache_mb"):
        FrameDataset(files, height=H, width=W, cache=True)
    for bad in (-1, float("inf"), "1GB", True):
        with pytest.raises(ConfigError, match="episode_cache_mb"):
            VideoDataModule([{"root": str(tmp_path)}], 4, 10, H, W, batch_size=2, episode_cache_mb=bad)


def test_the_datamodule_passes_the_budget_on(files, tmp_path):
    dm = VideoDataModule([{"root": str(tmp_path)}], 4, 10, H, W, batch_size=2, episode_cache_mb=1.0)
    dm.setup("fit")
    assert dm.train_sets[0].store.cache_bytes == 2**20 and dm.val_set.store.cache_bytes == 2**20
    default = VideoDataModule([{"root": str(tmp_path)}], 4, 10, H, W, batch_size=2)
    default.setup("fit")
    assert default.train_sets[0].store.cache_bytes == 0
