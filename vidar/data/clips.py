"""Datasets over stored episodes (any format): video clips for the video model, single frames for the IDM."""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from numbers import Real
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from vidar.data.episode_ref import EpisodeRef
from vidar.data.formats import as_episode
from vidar.data.observation import aggregate, build_prompt, layout, to_model_range
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError, DataError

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
    weight[weight < 1e-6] = 0.0  # on a stored frame: its neighbour is not needed (`blend_frames` skips it)
    if not weight.any():
        return values[lo]
    w = weight.reshape(-1, *([1] * (values.ndim - 1)))
    blended = (1 - w) * values[lo].astype(np.float64) + w * values[hi].astype(np.float64)
    return np.round(blended).astype(np.uint8) if values.dtype == np.uint8 else blended.astype(values.dtype)


def blend_frames(positions: np.ndarray, indices: np.ndarray, num_steps: int) -> np.ndarray:
    """Sorted unique stored steps a clip at `positions` needs: each frame, and its successor only where blended.

    A rate the stored one divides needs exactly the clip's frames, so nothing else is read from the file.
    """
    blended = positions - indices >= 1e-6
    return np.unique(np.concatenate([indices, np.minimum(indices[blended] + 1, num_steps - 1)]))


def episode_cache_bytes(episode_cache_mb: float, cache: bool | None = None) -> int:
    """Per-worker byte budget of whole aggregated episodes kept in memory; 0 reads only the frames an item needs.

    `cache` is the old switch: True kept every episode a worker touched, without bound (about 1 GB per
    640x720 episode per worker), so it is refused with the bounded replacement to use.
    """
    if cache is True:
        raise ConfigError(
            "cache=True kept every episode whole in each data-loader worker without bound and is gone; "
            "set episode_cache_mb (data.episode_cache_mb) to a per-worker budget in MB, or leave it at 0 "
            "to read only the frames each item needs"
        )
    if isinstance(episode_cache_mb, bool) or not isinstance(episode_cache_mb, Real) or not (
        math.isfinite(episode_cache_mb) and episode_cache_mb >= 0
    ):
        raise ConfigError(
            f"data.episode_cache_mb must be a finite number of MB >= 0 (0: no cache), got {episode_cache_mb!r}"
        )
    return int(episode_cache_mb * 2**20)


class _EpisodeStore:
    """Aggregated frames, actions, qpos and prompt of each episode, read per item or from a bounded LRU cache.

    Episodes are EpisodeRefs of any format (a path is taken as an HDF5 episode file). With no budget (the
    default) every `load` reads only the requested steps (one chunk per frame in HDF5, the frames around
    them in a video), so a worker holds one item's frames. With `cache_bytes` > 0 whole aggregated episodes
    are kept, least recently used dropped first, never more than the budget; episodes bigger than it are
    read per item. Each DataLoader worker has its own store, so the budget counts per worker.
    """

    def __init__(
        self,
        episodes: Sequence[EpisodeRef | Path],
        height: int,
        width: int,
        instruction: str | None,
        embodiment: str | EmbodimentSpec | None,
        cache_bytes: int = 0,
    ) -> None:
        if not episodes:
            raise DataError("no episodes given; check data.root (open_episodes) or the source list")
        self.episodes = [as_episode(e) for e in episodes]
        self.height, self.width = height, width
        self.instruction, self.embodiment, self.cache_bytes = instruction, embodiment, int(cache_bytes)
        self.meta = [e.meta() for e in self.episodes]
        self.specs = [e.embodiment(embodiment) for e in self.episodes]  # bad layouts fail here, before training
        for spec in dict.fromkeys(self.specs):
            layout(spec, height, width)
        for episode, meta in zip(self.episodes, self.meta):
            if meta["instruction"] is None and instruction is None:
                raise DataError(
                    f"{episode.label}: no `instruction` attribute (files from ACT's recorder have none); "
                    "set data.instruction (or the source's `instruction`) to the task text"
                )
        self._cached: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray, str]] = OrderedDict()
        self.cached_bytes = 0
        self._too_big_warned = False
        self.fingerprints = [f"{episode.fingerprint()}:{self.height}x{self.width}:{spec.name}:{hash_spec(spec)}"
                             for episode, spec in zip(self.episodes, self.specs)]

    def signal_dims(self) -> set[tuple[int | None, int | None]]:
        """The distinct (state, action) sizes the episodes store (None where one stores none)."""
        return {(m.get("state_dim"), m.get("action_dim")) for m in self.meta}

    @property
    def cached_episodes(self) -> list[int]:
        """File indices held in the cache, least recently used first."""
        return list(self._cached)

    def load(self, i: int, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """Frames uint8 [N,H,W,3], actions and qpos float32 [N,D], prompt for steps `indices` of file i."""
        if self.cache_bytes <= 0:
            return self._read(i, indices)
        entry = self._cached.get(i)
        if entry is not None:
            self._cached.move_to_end(i)
        else:
            frame_bytes = self.meta[i]["num_steps"] * self.height * self.width * 3
            if frame_bytes > self.cache_bytes:
                self._warn_too_big(i, frame_bytes)
                return self._read(i, indices)
            entry = self._read(i, None)
            self._insert(i, entry)
        frames, action, qpos, prompt = entry
        return frames[indices], _rows(action, indices), _rows(qpos, indices), prompt

    def _insert(self, i: int, entry: tuple[np.ndarray, np.ndarray, np.ndarray, str]) -> None:
        """Keep `entry`, dropping least recently used episodes until the cache fits its budget."""
        size = _entry_bytes(entry)
        if size > self.cache_bytes:
            return
        while self._cached and self.cached_bytes + size > self.cache_bytes:
            _, dropped = self._cached.popitem(last=False)
            self.cached_bytes -= _entry_bytes(dropped)
        self._cached[i] = entry
        self.cached_bytes += size

    def _warn_too_big(self, i: int, frame_bytes: int) -> None:
        """Say once per store that an episode does not fit the cache budget, so it is read per item."""
        if not self._too_big_warned:
            self._too_big_warned = True
            log.warning(
                "%s: its aggregated frames take %.0f MB, more than the episode cache's %.0f MB per worker; "
                "such episodes are read frame by frame (raise data.episode_cache_mb to cache them)",
                self.episodes[i].label, frame_bytes / 2**20, self.cache_bytes / 2**20,
            )

    def _read(self, i: int, indices: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """Read (some steps of) episode i and aggregate its views."""
        ep = self.episodes[i].read(instruction=self.instruction, embodiment=self.embodiment, frames=indices)
        spec = self.specs[i]
        frames = aggregate(ep.views, spec, self.height, self.width)
        return frames, ep.action, ep.qpos, build_prompt(spec, ep.instruction, ep.present)


def hash_spec(spec: EmbodimentSpec) -> str:
    """A short digest of what the prompt and the frame take from a spec (robot text, cameras, roles)."""
    import hashlib

    text = repr((spec.robot, [(c.name, c.role) for c in spec.cameras]))
    return hashlib.sha1(text.encode()).hexdigest()[:8]


def _rows(values: np.ndarray | None, indices: np.ndarray) -> np.ndarray | None:
    return None if values is None else values[indices]


def _entry_bytes(entry: tuple[np.ndarray, np.ndarray | None, np.ndarray | None, str]) -> int:
    """Memory of a cached episode's arrays."""
    return sum(a.nbytes for a in entry[:3] if a is not None)


class ClipDataset(Dataset):
    """Clips of `num_frames` aggregated frames at `fps`, from random (or fixed) start points.

    Each item reads only its clip's frames from the file; `episode_cache_mb` > 0 keeps whole aggregated
    episodes instead, up to that many MB per worker (least recently used dropped first).
    """

    def __init__(
        self,
        episodes: Sequence[EpisodeRef | Path],
        num_frames: int,
        fps: float,
        height: int,
        width: int,
        instruction: str | None = None,
        embodiment: str | EmbodimentSpec | None = None,
        samples_per_episode: int = 1,
        seed: int = 0,
        cache: bool | None = None,
        random_start: bool = True,
        episode_cache_mb: float = 0.0,
        signals: bool = True,
    ) -> None:
        if num_frames < 1 or not fps > 0 or samples_per_episode < 1:
            raise DataError(
                f"clip settings must be positive: num_frames={num_frames}, fps={fps}, "
                f"samples_per_episode={samples_per_episode}; fix data.num_frames / data.fps"
            )
        budget = episode_cache_bytes(episode_cache_mb, cache)
        self.store = _EpisodeStore(episodes, height, width, instruction, embodiment, budget)
        self.num_frames, self.fps = num_frames, float(fps)
        self.samples_per_episode, self.seed = samples_per_episode, seed
        self.random_start = random_start
        self.signals = bool(signals)
        """Whether items carry `actions` and `qpos` (when the episodes store them; a mixture of robots drops them)."""
        self.epoch = 0
        self._warned: set[int] = set()

    def set_epoch(self, epoch: int) -> None:
        """Mix the epoch into the random start points."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.store.episodes) * self.samples_per_episode

    def start_of(self, index: int) -> int:
        """Start frame of item `index`: random, or evenly spread fixed starts when random_start is False."""
        episode_idx, sample = divmod(index, self.samples_per_episode)
        meta = self.store.meta[episode_idx]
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
        episode_idx = index // self.samples_per_episode
        meta = self.store.meta[episode_idx]
        steps, src_fps = meta["num_steps"], meta["fps"]
        start = self.start_of(index)
        positions = clip_positions(steps, src_fps, self.fps, self.num_frames, start)
        indices = clip_frame_indices(steps, src_fps, self.fps, self.num_frames, start)
        needed = clip_span(src_fps, self.fps, self.num_frames)
        if steps < needed and episode_idx not in self._warned:
            self._warned.add(episode_idx)
            log.warning(
                "%s: %d steps is shorter than a clip (%d steps); the last frame and action are repeated",
                self.store.episodes[episode_idx].label, steps, needed,
            )
        stored = blend_frames(positions, indices, steps)
        frames, action, qpos, prompt = self.store.load(episode_idx, stored)
        item = {
            "video": to_model_range(resample(frames, positions, stored)),
            "prompt": prompt,
            "frame_indices": torch.from_numpy(indices),
            "clip_key": f"{self.store.fingerprints[episode_idx]}|{','.join(f'{p:g}' for p in positions.tolist())}",
        }
        if self.signals:
            for key, values in (("actions", action), ("qpos", qpos)):
                if values is not None:
                    item[key] = torch.from_numpy(np.ascontiguousarray(resample(values, positions, stored)))
        return item


class FrameDataset(Dataset):
    """Every `stride`-th aggregated frame of every episode with its action, for inverse dynamics, and its
    `progress` through the episode (t / (T - 1), for the progress model). With `action_chunk` = C > 0 each
    item also holds the C stored actions from its step on (`actions` [C, A], the last one repeated past the
    episode's end, `actions_valid` [C] False there), for a policy that predicts action chunks (`bc`).

    Each item reads its one frame from the file unless `episode_cache_mb` > 0 (as for ClipDataset).
    """

    def __init__(
        self,
        episodes: Sequence[EpisodeRef | Path],
        height: int,
        width: int,
        embodiment: str | EmbodimentSpec | None = None,
        stride: int = 1,
        cache: bool | None = None,
        episode_cache_mb: float = 0.0,
        action_chunk: int = 0,
    ) -> None:
        if stride < 1:
            raise DataError(f"frame stride must be >= 1, got {stride}; fix the IDM data stride")
        self.action_chunk = int(action_chunk)
        self._actions: dict[int, np.ndarray] = {}
        budget = episode_cache_bytes(episode_cache_mb, cache)
        self.store = _EpisodeStore(episodes, height, width, "", embodiment, budget)
        for episode, meta in zip(self.store.episodes, self.store.meta):
            if meta.get("action_dim") is None or meta.get("state_dim") is None:
                raise DataError(f"{episode.label}: stores no {'actions' if meta.get('action_dim') is None else 'state'}; "
                                "the inverse dynamics model trains on episodes with both (a video-only source can "
                                "feed the video model only: list it in data.mixture, not as the IDM's data)")
        self.embodiment = self.store.specs[0]
        """The action layout every item follows (the first episode's; the others must share it)."""
        for episode, spec in zip(self.store.episodes, self.store.specs):
            if spec.action_names != self.embodiment.action_names:
                raise DataError(f"{episode.label}: embodiment {spec.name!r} has actions {list(spec.action_names)}, "
                                f"but {self.store.episodes[0].label} has {self.embodiment.name!r}'s "
                                f"{list(self.embodiment.action_names)}; an IDM learns one robot's actions")
        self.items = [(i, t) for i, m in enumerate(self.store.meta) for t in range(0, m["num_steps"], stride)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        episode_idx, t = self.items[index]
        frames, action, qpos, _ = self.store.load(episode_idx, np.array([t]))
        steps = self.store.meta[episode_idx]["num_steps"]
        item = {
            "frame": to_model_range(frames[0]),
            "progress": torch.tensor(t / max(steps - 1, 1), dtype=torch.float32),
            "action": torch.from_numpy(np.ascontiguousarray(action[0])),
            "qpos": torch.from_numpy(np.ascontiguousarray(qpos[0])),
        }
        if self.action_chunk > 0:
            if episode_idx not in self._actions:  # the episode's actions, read once without a frame
                self._actions[episode_idx] = self.store.episodes[episode_idx].actions()
            rows = np.arange(t, t + self.action_chunk)
            chunk = self._actions[episode_idx][np.minimum(rows, steps - 1)]
            item["actions"] = torch.from_numpy(np.ascontiguousarray(chunk))
            item["actions_valid"] = torch.from_numpy(rows < steps)
        return item
