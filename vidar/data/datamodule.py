"""Lightning datamodules over one or several episode folders (sources)."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import lightning as L
import torch
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from vidar.data.augment import AugmentedDataset, FrameAugment, plain_dataset, prepare_dataset
from vidar.data.clips import ClipDataset, FrameDataset, episode_cache_bytes
from vidar.data.episode_ref import EpisodeRef
from vidar.data.mixture import mixture_sampler
from vidar.data.sources import SOURCE_KEYS, source_episodes
from vidar.errors import DataError

log = logging.getLogger(__name__)

_SOURCE_KEYS = {"root", *SOURCE_KEYS}


def parse_sources(sources: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Check data sources ({root, instruction?, weight?, format?, cameras?, episodes?}); fill in the optional keys.

    `format` is auto (default), hdf5 or lerobot; `cameras` maps views to stored camera keys; `episodes`
    selects episodes by index.
    """
    if not sources:
        raise DataError("data.sources is empty; give at least one source like {root: data/sim}")
    parsed = []
    for i, source in enumerate(sources):
        if not isinstance(source, Mapping) or "root" not in source:
            raise DataError(f"data.sources[{i}] must be a mapping with a `root` folder, got {source!r}")
        unknown = set(source) - _SOURCE_KEYS
        if unknown:
            raise DataError(
                f"data.sources[{i}] has unknown keys {sorted(unknown)}; allowed: {sorted(_SOURCE_KEYS)}"
            )
        parsed.append({"root": str(source["root"]), **{key: source.get(key) for key in sorted(_SOURCE_KEYS - {"root"})}})
    given = [s["weight"] is not None for s in parsed]
    if any(given) and not all(given):
        raise DataError("give a `weight` to every entry of data.sources or to none (none = in proportion to size)")
    return parsed


def split_episodes(
    sources: list[dict[str, Any]], val_episodes: int, embodiment: Any = None
) -> tuple[list[list[EpisodeRef]], list[EpisodeRef]]:
    """Episodes per source for training, and the last `val_episodes` of the first source for validation."""
    train = [source_episodes(s, embodiment) for s in sources]
    first = train[0]
    if val_episodes <= 0:
        return train, []
    if len(first) == 1:
        log.warning("%s holds one episode only: it is used for both training and validation", sources[0]["root"])
        return train, list(first)
    held = min(val_episodes, len(first) - 1)
    if held < val_episodes:
        log.warning(
            "%s has %d episodes: holding out %d for validation, not %d",
            sources[0]["root"], len(first), held, val_episodes,
        )
    train[0] = first[:-held]
    return train, first[-held:]


class _SourcesDataModule(L.LightningDataModule, ABC):
    """Shared logic: sources, train/val split, mixture sampling and loaders.

    `episode_cache_mb` is each dataset's per-worker budget of whole aggregated episodes kept in memory;
    0 (the default) reads only the frames each item needs from the files.
    """

    def __init__(
        self,
        sources: Sequence[Mapping[str, Any]],
        batch_size: int,
        num_workers: int,
        val_episodes: int,
        seed: int,
        episode_cache_mb: float = 0.0,
        embodiment: Any = None,
    ) -> None:
        super().__init__()
        self.sources = parse_sources(sources)
        self.embodiment = embodiment
        self.batch_size, self.num_workers = batch_size, num_workers
        self.val_episodes, self.seed = val_episodes, seed
        episode_cache_bytes(episode_cache_mb)  # a bad budget fails here, before any file is listed
        self.episode_cache_mb = episode_cache_mb
        self.train_sets: list[Dataset] = []
        self.val_set: Dataset | None = None

    @abstractmethod
    def _build(self, episodes: list[EpisodeRef], source: dict[str, Any], train: bool) -> Dataset:
        """The dataset of one source."""

    def setup(self, stage: str | None = None) -> None:
        """List episodes, hold out validation files and build the datasets (once)."""
        if self.train_sets:
            return
        train, val = split_episodes(self.sources, self.val_episodes, self.embodiment)
        self.train_sets = [self._build(e, s, train=True) for e, s in zip(train, self.sources)]
        self.val_set = self._build(val, self.sources[0], train=False) if val else None
        sizes = [len(d) for d in self.train_sets]
        log.info("data: %s training items, %d validation items", sizes, len(self.val_set or []))

    def _loader(self, dataset: Dataset, **kwargs: Any) -> DataLoader:
        """A DataLoader with this module's batch size and workers."""
        return DataLoader(
            dataset, batch_size=self.batch_size, num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0, **kwargs,
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled clips of one source, or a size/weight-proportional mixture of several; each training
        dataset's wrappers are prepared first (`prepare_dataset`), here in the main process."""
        for dataset in self.train_sets:
            prepare_dataset(dataset)
        if len(self.train_sets) == 1:
            return self._loader(self.train_sets[0], shuffle=True)
        sizes = [len(d) for d in self.train_sets]
        weights = None if self.sources[0]["weight"] is None else [float(s["weight"]) for s in self.sources]
        sampler = mixture_sampler(sizes, weights, num_samples=sum(sizes), seed=self.seed)
        return self._loader(ConcatDataset(self.train_sets), sampler=sampler)

    def val_dataloader(self) -> DataLoader | list:
        """Fixed-start items of the held-out episodes (an empty list when val_episodes is 0)."""
        return self._loader(self.val_set, shuffle=False) if self.val_set is not None else []


class VideoDataModule(_SourcesDataModule):
    """Clips for the video model from one or several sources, mixed by size or by weight."""

    def __init__(
        self,
        sources: Sequence[Mapping[str, Any]],
        num_frames: int,
        fps: float,
        height: int,
        width: int,
        batch_size: int,
        num_workers: int = 0,
        val_episodes: int = 1,
        samples_per_episode: int = 4,
        seed: int = 0,
        embodiment: Any = None,
        episode_cache_mb: float = 0.0,
    ) -> None:
        super().__init__(sources, batch_size, num_workers, val_episodes, seed, episode_cache_mb, embodiment)
        self.num_frames, self.fps, self.height, self.width = num_frames, fps, height, width
        self.samples_per_episode = samples_per_episode

    def setup(self, stage: str | None = None) -> None:
        """The datasets; clips carry `actions` / `qpos` only when every source stores them at one size (the video
        model needs neither; a mixture of robots or a video-only source cannot stack them into one batch)."""
        if self.train_sets:
            return
        super().setup(stage)
        sets = [*self.train_sets, *([self.val_set] if self.val_set is not None else [])]
        dims = set().union(*(d.store.signal_dims() for d in sets))
        if len(dims) > 1 or any(None in pair for pair in dims):
            log.info("video clips carry no actions / qpos: the sources store %s (state, action) entries per step",
                     sorted(dims, key=str))
            for dataset in sets:
                dataset.signals = False
        robots = sorted({spec.name for d in sets for spec in d.store.specs})
        log.info("video data: embodiments %s", ", ".join(robots))

    def _build(self, episodes: list[EpisodeRef], source: dict[str, Any], train: bool) -> Dataset:
        """Random-start clips for training, evenly spread fixed starts for validation."""
        return ClipDataset(
            episodes, self.num_frames, self.fps, self.height, self.width,
            instruction=source["instruction"], embodiment=self.embodiment,
            samples_per_episode=self.samples_per_episode, seed=self.seed, random_start=train,
            episode_cache_mb=self.episode_cache_mb,
        )


class FrameDataModule(_SourcesDataModule):
    """Single aggregated frames with their actions, for the inverse dynamics model.

    `eval_sources` names extra held-out splits ({name: {root}}, e.g. `unseen_background`): each is
    validated next to the target's own held-out episodes (`val`), and `split_datasets()` gives
    every split, the training one included, for the final summary (`vidar.idm.evaluate`).
    `val_train_episodes` > 0 also validates the first that many training episodes, unaugmented, as split
    `train` (`idm/train_accuracy`: the paper's stopping criterion, 95%, can then end training).
    `train_wrapper`, when given, wraps each plain training dataset before augmentation (a `WrappedDataset`, e.g.
    `vidar.idm.codec_round_trip.RoundTripFrames`); validation and the final scores read the plain frames.
    """

    def __init__(
        self,
        sources: Sequence[Mapping[str, Any]],
        height: int,
        width: int,
        batch_size: int,
        num_workers: int = 0,
        val_episodes: int = 1,
        stride: int = 1,
        seed: int = 0,
        embodiment: str = "aloha",
        augment: Mapping[str, Any] | None = None,
        eval_sources: Mapping[str, Mapping[str, Any]] | None = None,
        episode_cache_mb: float = 0.0,
        val_train_episodes: int = 0,
        action_chunk: int = 0,
        train_wrapper: Callable[[Dataset], Dataset] | None = None,
    ) -> None:
        super().__init__(sources, batch_size, num_workers, val_episodes, seed, episode_cache_mb, embodiment)
        self.height, self.width, self.stride = height, width, stride
        self.train_wrapper = train_wrapper
        self.action_chunk = int(action_chunk)
        self.val_train_episodes = int(val_train_episodes)
        self.train_check: Dataset | None = None
        self.augment = FrameAugment.from_config(augment, embodiment)
        self.eval_sources = {str(name): dict(source) for name, source in (eval_sources or {}).items()}
        reserved = sorted(set(self.eval_sources) & {"train", "val"})
        if reserved:
            raise DataError(f"IDM evaluation split names {reserved} are reserved (train and val are the target's "
                            "own); rename them in data.idm_eval")
        missing = [name for name, source in self.eval_sources.items() if not source.get("root")]
        if missing:
            raise DataError(f"IDM evaluation splits {missing} have no `root` folder; give data.idm_eval.NAME.root")
        self.eval_sets: dict[str, Dataset] = {}
        self._splits_ready = False

    def _build(self, episodes: list[EpisodeRef], source: dict[str, Any], train: bool) -> Dataset:
        """Every `stride`-th frame of the episodes; training items pass through `train_wrapper`, then `augment`
        ({color_jitter, flip})."""
        dataset = FrameDataset(episodes, self.height, self.width, embodiment=self.embodiment, stride=self.stride,
                               episode_cache_mb=self.episode_cache_mb, action_chunk=self.action_chunk)
        if not train:
            return dataset
        if self.train_wrapper is not None:
            dataset = self.train_wrapper(dataset)
        return AugmentedDataset(dataset, self.augment) if self.augment is not None else dataset

    def setup(self, stage: str | None = None) -> None:
        """The target's train / val split, and every episode of each evaluation split (once)."""
        super().setup(stage)
        if self._splits_ready:
            return
        self._splits_ready = True
        if self.val_train_episodes > 0:
            plain = plain_dataset(self.train_sets[0])
            self.train_check = self._build(plain.store.episodes[: self.val_train_episodes], self.sources[0], train=False)
        for name, source in self.eval_sources.items():
            self.eval_sets[name] = self._build(source_episodes(source, self.embodiment), source, train=False)
        log.info("IDM evaluation splits: %s", {name: len(d) for name, d in self.eval_sets.items()})

    @property
    def val_names(self) -> list[str]:
        """The name of each validation dataloader, in order: `val` (when held out), `train` (when checked), then
        the evaluation splits."""
        self.setup("fit")
        return [name for name, _ in self._validated()]

    def _validated(self) -> list[tuple[str, Dataset]]:
        """(name, dataset) of every validation split: val, train (when checked), then the evaluation splits."""
        first = [("val", self.val_set), ("train", self.train_check)]
        return [(name, d) for name, d in first if d is not None] + list(self.eval_sets.items())

    def val_dataloader(self) -> DataLoader | list:
        """The held-out target episodes, then one loader per evaluation split."""
        self.setup("fit")
        loaders = [self._loader(d, shuffle=False) for _, d in self._validated()]
        return loaders[0] if len(loaders) == 1 else loaders

    def split_datasets(self) -> dict[str, Dataset]:
        """Every split by name, without augmentation: train, val (when held out), then the evaluation splits."""
        self.setup("fit")
        train = [plain_dataset(d) for d in self.train_sets]
        splits: dict[str, Dataset] = {"train": train[0] if len(train) == 1 else ConcatDataset(train)}
        if self.val_set is not None:
            splits["val"] = self.val_set
        return splits | self.eval_sets

    def train_actions(self) -> Tensor:
        """All training actions float32 [N, action_dim], in item order, read without decoding a frame."""
        return self._train_signal(1, "actions")

    def train_states(self) -> Tensor:
        """All training joint states (qpos) float32 [N, state_dim], in item order, read without decoding a frame."""
        return self._train_signal(0, "states")

    def _train_signal(self, which: int, what: str) -> Tensor:
        """One of read_signals' (qpos, action) of every training item."""
        self.setup("fit")
        parts = []
        for dataset in self.train_sets:
            store = plain_dataset(dataset).store
            values = torch.cat([torch.from_numpy(e.read_signals(slice(None))[which][:: self.stride])
                                for e in store.episodes])
            if values.shape[0] != len(dataset):
                raise DataError(
                    f"the training episodes hold {values.shape[0]} {what} but {len(dataset)} frames; "
                    "a file changed while training started, restart the run"
                )
            parts.append(values)
        return torch.cat(parts)
