"""One demonstration episode: camera views, joint positions, actions and its instruction."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vidar.errors import DataError


@dataclass
class Episode:
    """A recorded episode: views {camera -> uint8 [T,H,W,3]}, qpos float32 [T,S] and action float32 [T,A].

    `qpos` and `action` are None for a source only the video model uses (video-only data); `present`
    names the views a stored camera feeds (the others are black), None when all are.
    """

    views: dict[str, np.ndarray]
    qpos: np.ndarray | None
    action: np.ndarray | None
    instruction: str
    embodiment: str = "aloha"
    fps: float = 50.0
    qvel: np.ndarray | None = None
    present: tuple[str, ...] | None = None
    sim: bool = True
    """Whether a simulator recorded it (ACT's HDF5 `sim` attribute; real data is not)."""
    spec: Any = None
    """The EmbodimentSpec of an embodiment read from data (not registered), kept when the episode is written."""

    @property
    def num_steps(self) -> int:
        """Number of time steps T."""
        if self.action is not None:
            return int(self.action.shape[0])
        return int(next(iter(self.views.values())).shape[0]) if self.views else 0

    def validate(self, source: str = "episode") -> Episode:
        """Check shapes, dtypes and lengths; raise DataError naming `source` and the field."""
        if self.action is not None:
            _check_signal(source, "action", self.action)
        t = self.num_steps
        if self.qpos is not None:
            _check_signal(source, "qpos", self.qpos, t)
            if self.qvel is not None:
                _check_signal(source, "qvel", self.qvel, t, self.qpos.shape[1])
        spec = self.spec if self.spec is not None else _registered(self.embodiment)
        for field, value, wanted in (("action", self.action, spec and spec.action_dim),
                                     ("qpos", self.qpos, spec and spec.state_dim)):
            if value is not None and wanted and value.shape[1] != wanted:
                raise DataError(
                    f"{source}: field `{field}` has {value.shape[1]} entries per step but embodiment "
                    f"{self.embodiment!r} uses {wanted}; record the full vector, or name this robot's embodiment"
                )
        if t < 1:
            raise DataError(f"{source}: field `action` has no time steps; re-record the episode")
        if not self.views:
            raise DataError(f"{source}: field `views` is empty; an episode needs at least one camera")
        for name, view in self.views.items():
            if view.dtype != np.uint8 or view.ndim != 4 or view.shape[-1] != 3:
                raise DataError(
                    f"{source}: view `{name}` must be uint8 [T,H,W,3], got {view.dtype} {view.shape}; "
                    "store RGB frames as 8-bit images"
                )
            if view.shape[0] != t:
                raise DataError(
                    f"{source}: view `{name}` has {view.shape[0]} frames but `action` has {t} steps; "
                    "every camera needs one frame per step"
                )
        if not isinstance(self.instruction, str):
            raise DataError(f"{source}: field `instruction` must be a string, got {type(self.instruction).__name__}")
        if not float(self.fps) > 0:
            raise DataError(f"{source}: field `fps` must be positive, got {self.fps}")
        return self


def _registered(name: str):
    """The registered embodiment called `name`, or None for one read from data (`lerobot:<robot>`)."""
    from vidar.embodiment import get_embodiment

    if ":" in name:
        return None
    return get_embodiment(name)


def _check_signal(source: str, field: str, value: np.ndarray, steps: int | None = None, dim: int | None = None) -> None:
    """Raise DataError unless `value` is a float32 [T,D] array (with `steps` rows and `dim` columns when given)."""
    if not isinstance(value, np.ndarray) or value.ndim != 2:
        got = getattr(value, "shape", type(value).__name__)
        raise DataError(f"{source}: field `{field}` must be a 2-D array [T, D], got {got}")
    if value.dtype != np.float32:
        raise DataError(
            f"{source}: field `{field}` must be float32, got {value.dtype}; convert with .astype(np.float32)"
        )
    if steps is not None and value.shape[0] != steps:
        raise DataError(
            f"{source}: field `{field}` has {value.shape[0]} rows but the episode has {steps} steps; "
            "every signal needs one row per step"
        )
    if dim is not None and value.shape[1] != dim:
        raise DataError(f"{source}: field `{field}` has {value.shape[1]} entries per step but `qpos` has {dim}; "
                        "velocities need one entry per joint position")
