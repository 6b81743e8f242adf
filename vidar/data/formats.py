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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vidar.data.cameras import camera_roles, match_cameras, parse_camera_map
from vidar.data.episode import Episode
from vidar.embodiment import ALOHA, EmbodimentSpec, get_embodiment
from vidar.errors import ConfigError, DataError

FORMATS = ("auto", "hdf5", "lerobot")
"""Values of data.format (and of a source's `format`)."""

LEROBOT_INFO = "meta/info.json"


@dataclass(frozen=True)
class SourceOptions:
    """How a data source's episodes are read: camera map, embodiment, prompt overrides, signal keys.

    `embodiment` is a registered name or spec, or None / `auto`: the data's own (an HDF5 file's
    `embodiment` attribute, else ALOHA; a LeRobot dataset's `meta/info.json`). `robot` and the camera map's
    roles replace the spec's prompt texts. `keys` maps `state` / `action` to the stored feature names.
    """

    cameras: Mapping[str, Any] | None = None
    embodiment: str | EmbodimentSpec | None = None
    robot: str | None = None
    keys: Mapping[str, str | None] | None = None

    @property
    def explicit(self) -> str | EmbodimentSpec | None:
        """The embodiment the source names, or None when it is read from the data."""
        return None if self.embodiment in (None, AUTO) else self.embodiment


AUTO = "auto"
SIGNAL_KEYS = ("state", "action")


class EpisodeRef(ABC):
    """One stored episode: its metadata, and the frames and signals of any of its steps on demand.

    A format implements `label`, `_load_meta`, `data_embodiment`, `read_views`, `read_signals` and
    `fingerprint`; `read` composes them into an `Episode` with the embodiment's views (missing ones black).
    """

    camera_prefix = ""
    """What the format puts before a camera's name in its keys (LeRobot: `observation.images.`)."""

    def __init__(self, options: SourceOptions | Mapping[str, Any] | None = None) -> None:
        if options is None or isinstance(options, SourceOptions):
            self.options = options or SourceOptions()
        else:  # a bare camera map, as before sources had options
            self.options = SourceOptions(cameras=options)
        self._meta: dict[str, Any] | None = None
        self._spec: EmbodimentSpec | None = None
        self._spec_key: str | None = None
        self._camera_map: dict[str, tuple[str, ...]] | None = None

    @property
    @abstractmethod
    def label(self) -> str:
        """How messages name the episode: its file, or its dataset folder and index."""

    @abstractmethod
    def _load_meta(self) -> dict[str, Any]:
        """num_steps, cameras (stored keys), image_shapes {key: (T,H,W,3)}, instruction (or None), fps,
        fps_from_file, embodiment (the recorded name, or None), state_dim / action_dim (None when not stored)."""

    def data_embodiment(self, default: str | EmbodimentSpec | None) -> EmbodimentSpec:
        """The embodiment the data itself records (its recorded name, else `default`, else ALOHA)."""
        return get_embodiment(self.meta()["embodiment"] or default or ALOHA)

    @abstractmethod
    def read_views(self, keys: Sequence[str], order: Any) -> dict[str, np.ndarray]:
        """Frames uint8 [N,H,W,3] of stored cameras `keys` at steps `order` (a slice or sorted unique indices)."""

    @abstractmethod
    def read_signals(self, order: Any) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """(qpos, action, qvel), float32 [N, D] each or None when not stored, at steps `order`."""

    @abstractmethod
    def fingerprint(self) -> str:
        """What the episode's content depends on (files, sizes, mtimes): changes when it is re-recorded."""

    def meta(self) -> dict[str, Any]:
        """The episode's metadata (read once)."""
        if self._meta is None:
            self._meta = self._load_meta()
        return self._meta

    def embodiment(self, default: str | EmbodimentSpec | None = None) -> EmbodimentSpec:
        """The episode's embodiment with the source's prompt overrides, checked against what the episode stores.

        The source's named embodiment, else `default`, else the data's own; an HDF5 file's recorded name wins.
        """
        default = None if default in (None, AUTO) else default
        key = default if default is None or isinstance(default, str) else default.name
        if self._spec is None or self._spec_key != key:
            try:
                spec = self.data_embodiment(self.options.explicit or default)
                spec = spec.described(self.options.robot, camera_roles(self.options.cameras, spec))
                self._camera_map = parse_camera_map(self.options.cameras, spec)
            except DataError as e:
                raise DataError(f"{self.label}: {e}") from None
            self._check_dims(spec)
            self._spec, self._spec_key = spec, key
        return self._spec

    def _check_dims(self, spec: EmbodimentSpec) -> None:
        """The stored state / action sizes against the spec's: a mismatch names both and the fix."""
        meta = self.meta()
        for field, stored, wanted in (("action", meta.get("action_dim"), spec.action_dim),
                                      ("state", meta.get("state_dim"), spec.state_dim)):
            if stored is not None and wanted and stored != wanted:
                raise DataError(
                    f"{self.label}: field `{field}` has {stored} entries per step but embodiment {spec.name!r} uses "
                    f"{wanted}; set the source's `embodiment` to this robot's (or `auto` to read it from the data)"
                )

    def actions(self) -> np.ndarray:
        """All actions float32 [T, D], read without decoding a frame."""
        action = self.read_signals(slice(None))[1]
        if action is None:
            raise DataError(f"{self.label}: stores no actions; the inverse dynamics model trains on episodes with "
                            "actions (a video-only source can feed the video model only)")
        return action

    def read(
        self,
        instruction: str | None = None,
        embodiment: str | EmbodimentSpec | None = None,
        fps: float | None = None,
        frames: Sequence[int] | None = None,
    ) -> Episode:
        """The episode (only steps `frames` when given) with the embodiment's views; missing views are black.

        The episode's own instruction and fps win; the arguments fill in what it does not record.
        """
        meta = self.meta()
        text = meta["instruction"] if meta["instruction"] is not None else instruction
        if text is None:
            raise DataError(
                f"{self.label}: no instruction recorded (files from ACT's recorder have none); "
                "set data.instruction (or the source's `instruction`) to the task text"
            )
        spec = self.embodiment(embodiment)
        found = match_cameras(self.label, meta["cameras"], spec, self._camera_map, self.camera_prefix)
        order, inverse = frame_selection(self.label, frames, meta["num_steps"])
        stored = self.read_views(sorted(set(found.values())), order)
        views = {view: stored[key][inverse] for view, key in found.items()}
        black = np.zeros_like(next(iter(views.values())))
        qpos, action, qvel = (None if v is None else v[inverse] for v in self.read_signals(order))
        episode = Episode(
            views={view: views.get(view, black) for view in spec.camera_names},
            qpos=qpos,
            action=action,
            instruction=text,
            embodiment=spec.name,
            fps=meta["fps"] if fps is None or meta["fps_from_file"] else float(fps),
            qvel=qvel,
            present=tuple(view for view in spec.camera_names if view in found),
            sim=bool(meta.get("sim")),
            spec=spec,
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
    embodiment: str | EmbodimentSpec | None = None,
    robot: str | None = None,
    keys: Mapping[str, str | None] | None = None,
) -> list[EpisodeRef]:
    """The episodes of the dataset in `root` (only the indices `episodes` when given), in order.

    `cameras` ({view: stored key, [keys] or {key, role}}) says which stored camera feeds each view of the
    embodiment; by default a view is fed by the camera named like it or one of its aliases. `embodiment`
    (a name or spec; None / `auto`: the data's own), `robot` and `keys` are the source's (`SourceOptions`).
    Only the selected episodes' files are checked and read.
    """
    if format not in FORMATS:
        raise ConfigError(f"data format {format!r} is not one of {', '.join(FORMATS)}; set data.format "
                          "(or the source's `format`)")
    options = SourceOptions(cameras, embodiment, robot, _signal_keys(keys))
    if options.explicit is not None:
        get_embodiment(options.explicit)  # an unknown name fails before any file is read
    kind = detect_format(root) if format == "auto" else format
    if kind == "lerobot":
        from vidar.data.lerobot import LeRobotFolder

        refs = LeRobotFolder(root, options.keys).episodes(episodes, options)
        if refs:
            refs[0].embodiment()  # a camera map or embodiment that does not fit the data fails here
        return refs
    if options.keys:
        raise ConfigError(f"{root}: `keys` maps LeRobot feature names; ACT HDF5 files keep /observations/qpos and "
                          "/action (drop the source's `keys`)")
    from vidar.data.hdf5 import Hdf5Episode, list_episodes

    files = list_episodes(root)
    return [Hdf5Episode(files[i], options) for i in _positions(root, episodes, len(files))]


def _signal_keys(keys: Mapping[str, str | None] | None) -> dict[str, str | None] | None:
    """A source's `keys` node ({state: KEY, action: KEY}, null: not stored), checked."""
    if keys is None:
        return None
    if not isinstance(keys, Mapping) or set(keys) - set(SIGNAL_KEYS):
        raise ConfigError(f"a source's `keys` maps {' and '.join(SIGNAL_KEYS)} to stored feature names (null: the "
                          f"data has none), e.g. {{state: state, action: actions}}; got {keys!r}")
    return {k: (None if v is None else str(v)) for k, v in keys.items()}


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
