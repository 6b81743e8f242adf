"""Episodes on disk in any supported format, behind one interface.

`open_episodes(root, format)` lists a folder's episodes as `EpisodeRef`s: ACT's HDF5 files (`hdf5`,
`vidar.data.hdf5`) or a LeRobot dataset of codebase v2.0/v2.1/v3.0 (`lerobot`, `vidar.data.lerobot`);
`auto` tells them apart by what is in the folder. A ref is small and picklable (DataLoader workers
get copies) and reads only the steps asked for, so datasets, conversion and the policy treat every
format alike.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vidar.data.cameras import CameraMap, match_cameras, parse_camera_map
from vidar.data.embodiment import get_embodiment
from vidar.data.episode import Episode
from vidar.errors import ConfigError, DataError

FORMATS = ("auto", "hdf5", "lerobot")
"""Values of data.format (and of a source's `format`)."""

LEROBOT_INFO = "meta/info.json"


class EpisodeRef(ABC):
    """One stored episode: its metadata, and the frames and signals of any of its steps on demand.

    A format implements `label`, `_load_meta`, `read_views`, `read_signals` and `fingerprint`; `read`
    composes them into an `Episode` with the embodiment's views (missing ones black).
    """

    camera_prefix = ""
    """What the format puts before a camera's name in its keys (LeRobot: `observation.images.`)."""

    def __init__(self, cameras: CameraMap | None = None) -> None:
        self.cameras = cameras
        self._meta: dict[str, Any] | None = None

    @property
    @abstractmethod
    def label(self) -> str:
        """How messages name the episode: its file, or its dataset folder and index."""

    @abstractmethod
    def _load_meta(self) -> dict[str, Any]:
        """num_steps, cameras (stored keys), image_shapes {key: (T,H,W,3)}, instruction (or None), fps,
        fps_from_file, embodiment (or None when not recorded)."""

    @abstractmethod
    def read_views(self, keys: Sequence[str], order: Any) -> dict[str, np.ndarray]:
        """Frames uint8 [N,H,W,3] of stored cameras `keys` at steps `order` (a slice or sorted unique indices)."""

    @abstractmethod
    def read_signals(self, order: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(qpos, action, qvel or None), float32 [N, D], at steps `order`."""

    @abstractmethod
    def fingerprint(self) -> str:
        """What the episode's content depends on (files, sizes, mtimes): changes when it is re-recorded."""

    def meta(self) -> dict[str, Any]:
        """The episode's metadata (read once)."""
        if self._meta is None:
            self._meta = self._load_meta()
        return self._meta

    def actions(self) -> np.ndarray:
        """All actions float32 [T, D], read without decoding a frame."""
        return self.read_signals(slice(None))[1]

    def read(
        self,
        instruction: str | None = None,
        embodiment: str | None = None,
        fps: float | None = None,
        frames: Sequence[int] | None = None,
    ) -> Episode:
        """The episode (only steps `frames` when given) with the embodiment's views; missing views are black.

        The episode's own instruction, embodiment and fps win; the arguments fill in what it does not record.
        """
        meta = self.meta()
        text = meta["instruction"] if meta["instruction"] is not None else instruction
        if text is None:
            raise DataError(
                f"{self.label}: no instruction recorded (files from ACT's recorder have none); "
                "set data.instruction (or the source's `instruction`) to the task text"
            )
        name = meta["embodiment"] or embodiment or "aloha"
        try:
            spec = get_embodiment(name)
        except DataError as e:
            raise DataError(f"{self.label}: {e}") from None
        found = match_cameras(self.label, meta["cameras"], spec, self.cameras, self.camera_prefix)
        order, inverse = frame_selection(self.label, frames, meta["num_steps"])
        stored = self.read_views(sorted(set(found.values())), order)
        views = {view: stored[key][inverse] for view, key in found.items()}
        black = np.zeros_like(next(iter(views.values())))
        qpos, action, qvel = self.read_signals(order)
        episode = Episode(
            views={view: views.get(view, black) for view in spec.camera_names},
            qpos=qpos[inverse],
            action=action[inverse],
            instruction=text,
            embodiment=name,
            fps=meta["fps"] if fps is None or meta["fps_from_file"] else float(fps),
            qvel=None if qvel is None else qvel[inverse],
        )
        return episode.validate(self.label)


def frame_selection(source: str, frames: Sequence[int] | None, steps: int) -> tuple[Any, Any]:
    """Increasing unique indices to read, and how to expand them back to the requested order."""
    if frames is None:
        return slice(None), slice(None)
    idx = np.asarray(frames, dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= steps:
        raise DataError(f"{source}: requested frames must be non-empty indices in [0, {steps}), got {list(frames)}")
    order, inverse = np.unique(idx, return_inverse=True)
    return order, inverse


def detect_format(root: str | Path) -> str:
    """`lerobot` for a folder with meta/info.json, `hdf5` for one with *.hdf5 episodes; DataError otherwise."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"data folder {root} does not exist or is not a folder; collect demonstrations with "
                        f"`python -m vidar collect out={root}` or set data.root")
    if (root / LEROBOT_INFO).is_file():
        return "lerobot"
    if any(root.glob("*.hdf5")):
        return "hdf5"
    raise DataError(
        f"data folder {root} holds no episodes: no ACT HDF5 files (*.hdf5) and no LeRobot dataset ({LEROBOT_INFO}); "
        f"collect demonstrations with `python -m vidar collect out={root}` or point data.root at a dataset"
    )


def open_episodes(
    root: str | Path,
    format: str = "auto",
    cameras: Mapping[str, Any] | None = None,
    episodes: Sequence[int] | None = None,
    embodiment: str = "aloha",
) -> list[EpisodeRef]:
    """The episodes of the dataset in `root` (only the indices `episodes` when given), in order.

    `cameras` ({view: stored key or [keys]}) says which stored camera feeds each view of `embodiment`;
    by default a view is fed by the camera named like it or one of its aliases.
    """
    if format not in FORMATS:
        raise ConfigError(f"data format {format!r} is not one of {', '.join(FORMATS)}; set data.format "
                          "(or the source's `format`)")
    camera_map = parse_camera_map(cameras, get_embodiment(embodiment))
    kind = detect_format(root) if format == "auto" else format
    if kind == "lerobot":
        from vidar.data.lerobot import LeRobotFolder

        return LeRobotFolder(root).episodes(episodes, camera_map)
    from vidar.data.hdf5 import Hdf5Episode, list_episodes

    files = list_episodes(root)
    return [Hdf5Episode(files[i], camera_map) for i in _positions(root, episodes, len(files))]


def _positions(root: str | Path, episodes: Sequence[int] | None, count: int) -> list[int]:
    """Indices `episodes` (all when None) of a folder holding `count` episode files, checked."""
    if episodes is None:
        return list(range(count))
    bad = [i for i in episodes if not isinstance(i, (int, np.integer)) or not 0 <= i < count]
    if bad:
        raise DataError(f"episode indices {bad} are out of range: {root} holds {count} episode files "
                        f"(0-{count - 1} in natural file order); fix data.episodes (or the source's `episodes`)")
    return [int(i) for i in episodes]


def as_episode(item: EpisodeRef | str | Path) -> EpisodeRef:
    """An EpisodeRef as it is; a path as the HDF5 episode file it names."""
    if isinstance(item, EpisodeRef):
        return item
    from vidar.data.hdf5 import Hdf5Episode

    return Hdf5Episode(Path(item))
