"""Datasets over episode files: video clips for the video model, single frames for the IDM."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from vidar.data.embodiment import get_embodiment
from vidar.data.hdf5 import read_episode, read_episode_meta
from vidar.data.observation import aggregate, build_prompt
from vidar.errors import DataError

log = logging.getLogger(__name__)


def clip_frame_times(num_frames: int, fps: float) -> np.ndarray:
    """Seconds after its first frame of every frame of a clip at `fps`: the even grid the video model learns.

    Training clips are sampled on it and the policy times imagined frames with it, so a generated frame's
    action is executed at the time the model meant.
    """
    return np.arange(num_frames) / float(fps)


def clip_positions(num_steps: int, source_fps: float, target_fps: float, num_frames: int, start: int = 0) -> np.ndarray:
    """Positions (fractional stored-step indices) of a clip's frames from `start`, clamped to the episode."""
    return np.minimum(start + clip_frame_times(num_frames, target_fps) * source_fps, num_steps - 1)


def clip_frame_indices(
    num_steps: int, source_fps: float, target_fps: float, num_frames: int, start: int = 0
) -> np.ndarray:
    """The stored frame at or before each clip frame's position (the frame itself when the rate divides evenly)."""
    return np.floor(clip_positions(num_steps, source_fps, target_fps, num_frames, start) + 1e-6).astype(np.int64)


def clip_span(source_fps: float, target_fps: float, num_frames: int) -> int:
    """Number of episode steps a clip covers, first and last frame (and the one it is blended with) included."""
    return int(np.ceil((num_frames - 1) * source_fps / target_fps - 1e-6)) + 1


def max_clip_start(num_steps: int, source_fps: float, target_fps: float, num_frames: int) -> int:
    """Largest start index whose clip fits in the episode (0 when the episode is too short)."""
    return max(num_steps - clip_span(source_fps, target_fps, num_frames), 0)


def resample(values: np.ndarray, positions: np.ndarray, stored: np.ndarray) -> np.ndarray:
    """Values [N, ...] at stored indices `stored` -> values at fractional `positions`, linear in between.

    uint8 frames are blended and rounded: a rate the stored rate does not divide is resampled evenly,
    never picked as uneven frame indices.
    """
    lo = np.clip(np.searchsorted(stored, np.floor(positions + 1e-6), side="left"), 0, len(stored) - 1)
    hi = np.minimum(lo + 1, len(stored) - 1)
    weight = np.clip(positions - stored[lo], 0.0, 1.0)
    if np.all(weight < 1e-6):
        return values[lo]
    w = weight.reshape(-1, *([1] * (values.ndim - 1)))
    blended = (1 - w) * values[lo].astype(np.float64) + w * values[hi].astype(np.float64)
    return np.round(blended).astype(np.uint8) if values.dtype == np.uint8 else blended.astype(values.dtype)


def to_model_range(frames: np.ndarray) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float32 [..., 3, H, W] in [-1, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).movedim(-1, -3)
    return x.float().div_(127.5).sub_(1.0)


class _EpisodeStore:
    """Aggregated frames, actions, qpos and prompt of each file, optionally cached in memory."""

    def __init__(
        self, files: Sequence[Path], height: int, width: int, instruction: str | None, embodiment: str, cache: bool
    ) -> None:
        if not files:
            raise DataError("no episode files given; check data.root (list_episodes) or the source list")
        self.files = [Path(p) for p in files]
        self.height, self.width = height, width
        self.instruction, self.embodiment, self.cache = instruction, embodiment, cache
        get_embodiment(embodiment)
        self.meta = [read_episode_meta(p) for p in self.files]
        for path, meta in zip(self.files, self.meta):
            if meta["instruction"] is None and instruction is None:
                raise DataError(
                    f"{path}: no `instruction` attribute (files from ACT's recorder have none); "
                    "set data.instruction (or the source's `instruction`) to the task text"
                )
        self._cached: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, str]] = {}
        self.fingerprints = [self._fingerprint(path) for path in self.files]

    def _fingerprint(self, path: Path) -> str:
        """What the aggregated frames of `path` depend on: the file (path, size, mtime) and the layout."""
        stat = path.stat()
        return f"{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}:{self.height}x{self.width}:{self.embodiment}"

    def load(self, i: int, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """Frames uint8 [N,H,W,3], actions and qpos float32 [N,D], prompt for steps `indices` of file i."""
        if self.cache:
            if i not in self._cached:
                self._cached[i] = self._read(i, None)
            frames, action, qpos, prompt = self._cached[i]
            return frames[indices], action[indices], qpos[indices], prompt
        return self._read(i, indices)

    def _read(self, i: int, indices: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """Read (some steps of) file i and aggregate its views."""
        ep = read_episode(self.files[i], instruction=self.instruction, embodiment=self.embodiment, frames=indices)
        spec = get_embodiment(ep.embodiment)
        frames = aggregate(ep.views, spec, self.height, self.width)
        return frames, ep.action, ep.qpos, build_prompt(spec, ep.instruction)


class ClipDataset(Dataset):
    """Clips of `num_frames` aggregated frames at `fps`, from random (or fixed) start points."""

    def __init__(
        self,
        files: list[Path],
        num_frames: int,
        fps: float,
        height: int,
        width: int,
        instruction: str | None = None,
        embodiment: str = "aloha",
        samples_per_episode: int = 1,
        seed: int = 0,
        cache: bool = True,
        random_start: bool = True,
    ) -> None:
        if num_frames < 1 or not fps > 0 or samples_per_episode < 1:
            raise DataError(
                f"clip settings must be positive: num_frames={num_frames}, fps={fps}, "
                f"samples_per_episode={samples_per_episode}; fix data.num_frames / data.fps"
            )
        self.store = _EpisodeStore(files, height, width, instruction, embodiment, cache)
        self.num_frames, self.fps = num_frames, float(fps)
        self.samples_per_episode, self.seed = samples_per_episode, seed
        self.random_start = random_start
        self.epoch = 0
        self._warned: set[int] = set()

    def set_epoch(self, epoch: int) -> None:
        """Mix the epoch into the random start points."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.store.files) * self.samples_per_episode

    def start_of(self, index: int) -> int:
        """Start frame of item `index`: random, or evenly spread fixed starts when random_start is False."""
        file_idx, sample = divmod(index, self.samples_per_episode)
        meta = self.store.meta[file_idx]
        hi = max_clip_start(meta["num_steps"], meta["fps"], self.fps, self.num_frames)
        if self.random_start:
            draw = int(torch.randint(0, 2**31 - 1, ()).item())
            rng = np.random.default_rng([self.seed, self.epoch, index, draw])
            return int(rng.integers(0, hi + 1))
        if self.samples_per_episode == 1:
            return 0
        return round(sample * hi / (self.samples_per_episode - 1))

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"clip index {index} out of range for {len(self)} clips")
        file_idx = index // self.samples_per_episode
        meta = self.store.meta[file_idx]
        steps, src_fps = meta["num_steps"], meta["fps"]
        start = self.start_of(index)
        positions = clip_positions(steps, src_fps, self.fps, self.num_frames, start)
        indices = clip_frame_indices(steps, src_fps, self.fps, self.num_frames, start)
        needed = clip_span(src_fps, self.fps, self.num_frames)
        if steps < needed and file_idx not in self._warned:
            self._warned.add(file_idx)
            log.warning(
                "%s: %d steps is shorter than a clip (%d steps); the last frame and action are repeated",
                self.store.files[file_idx], steps, needed,
            )
        stored = np.unique(np.concatenate([indices, np.minimum(indices + 1, steps - 1)]))
        frames, action, qpos, prompt = self.store.load(file_idx, stored)
        frames, action, qpos = (resample(v, positions, stored) for v in (frames, action, qpos))
        return {
            "video": to_model_range(frames),
            "prompt": prompt,
            "actions": torch.from_numpy(np.ascontiguousarray(action)),
            "qpos": torch.from_numpy(np.ascontiguousarray(qpos)),
            "frame_indices": torch.from_numpy(indices),
            "clip_key": f"{self.store.fingerprints[file_idx]}|{','.join(f'{p:g}' for p in positions.tolist())}",
        }


class FrameDataset(Dataset):
    """Every `stride`-th aggregated frame of every episode with its action, for inverse dynamics."""

    def __init__(
        self,
        files: list[Path],
        height: int,
        width: int,
        embodiment: str = "aloha",
        stride: int = 1,
        cache: bool = True,
    ) -> None:
        if stride < 1:
            raise DataError(f"frame stride must be >= 1, got {stride}; fix the IDM data stride")
        self.store = _EpisodeStore(files, height, width, "", embodiment, cache)
        self.items = [(i, t) for i, m in enumerate(self.store.meta) for t in range(0, m["num_steps"], stride)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        file_idx, t = self.items[index]
        frames, action, qpos, _ = self.store.load(file_idx, np.array([t]))
        return {
            "frame": to_model_range(frames[0]),
            "action": torch.from_numpy(np.ascontiguousarray(action[0])),
            "qpos": torch.from_numpy(np.ascontiguousarray(qpos[0])),
        }
