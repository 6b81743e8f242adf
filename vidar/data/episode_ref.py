"""One stored episode behind one interface, whatever its format: `EpisodeRef`, and how a source's episodes
are read (`SourceOptions`). The formats implement it (`vidar.data.hdf5`, `vidar.data.lerobot`);
`vidar.data.formats` finds a folder's episodes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vidar.data.cameras import camera_roles, match_cameras, parse_camera_map
from vidar.data.episode import Episode
from vidar.embodiment import ALOHA, EmbodimentSpec, get_embodiment
from vidar.errors import DataError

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
