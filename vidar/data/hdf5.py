"""Episodes on disk in ACT's HDF5 layout, plus vidar's attributes (instruction, embodiment, fps)."""

from __future__ import annotations

import io
import json
import logging
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from vidar.atomic import atomic_path
from vidar.data.episode import Episode
from vidar.data.episode_ref import EpisodeRef, SourceOptions
from vidar.embodiment import ALOHA, get_embodiment, spec_from_dict
from vidar.errors import DataError

log = logging.getLogger(__name__)

IMAGES = "/observations/images"
QPOS = "/observations/qpos"
QVEL = "/observations/qvel"
ACTION = "/action"
ACT_FPS = ALOHA.control_hz  # ACT's recorder stores every control step of an ALOHA


def write_episode(path: str | Path, episode: Episode, compress: bool = True) -> Path:
    """Write `episode` to `path` atomically (temp file in the same folder, then rename)."""
    return write_episode_parts(path, [episode], compress)


def write_episode_parts(path: str | Path, parts: Iterable[Episode], compress: bool = True,
                        label: str | None = None) -> Path:
    """Write an episode given as consecutive parts (Episodes of some steps each), atomically.

    A long full-size episode (e.g. converted from a LeRobot video) is written part by part and never
    held in memory whole; the first part gives the instruction, embodiment, fps and cameras.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, fsync=True) as tmp:
        with h5py.File(tmp, "w") as f:
            steps = 0
            for part in parts:
                part.validate(label or str(path))
                if steps == 0:
                    _create_layout(f, part, compress)
                _append(path, f, part, steps)
                steps += part.num_steps
            if steps == 0:
                raise DataError(f"{path}: no steps to write; an episode needs at least one")
    return path


def _create_layout(f: h5py.File, first: Episode, compress: bool) -> None:
    """Root attributes and growable datasets shaped after the episode's first part."""
    f.attrs["sim"] = bool(first.sim)
    f.attrs["instruction"] = first.instruction
    f.attrs["embodiment"] = first.embodiment
    if first.spec is not None and ":" in first.embodiment:  # read from data, not registered: keep the whole spec
        f.attrs["embodiment_spec"] = json.dumps(first.spec.to_dict())
    f.attrs["fps"] = float(first.fps)
    f.attrs["qvel_recorded"] = first.qvel is not None  # zeros stand in for ACT's loader otherwise
    images = f.create_group(IMAGES)
    for name, view in first.views.items():
        images.create_dataset(
            name, shape=(0, *view.shape[1:]), maxshape=(None, *view.shape[1:]), dtype=np.uint8,
            chunks=(1, *view.shape[1:]), compression="gzip" if compress else None,
            compression_opts=4 if compress else None,
        )
    signals = {QPOS: first.qpos, QVEL: _qvel(first), ACTION: first.action}
    for field, value in signals.items():
        if value is not None:
            dim = value.shape[1]
            f.create_dataset(field, shape=(0, dim), maxshape=(None, dim), dtype=np.float32, chunks=True)


def _append(path: Path, f: h5py.File, part: Episode, start: int) -> None:
    """Add `part`'s steps after the first `start` ones."""
    images = f[IMAGES]
    if set(part.views) != set(images):
        raise DataError(f"{path}: a part of the episode has cameras {sorted(part.views)}, the first had "
                        f"{sorted(images)}; every part needs the same cameras")
    stop = start + part.num_steps
    signals = [(field, data) for field, data in ((QPOS, part.qpos), (QVEL, _qvel(part)), (ACTION, part.action))]
    if any((field in f) != (data is not None) for field, data in signals):
        raise DataError(f"{path}: a part of the episode has signals {[k for k, d in signals if d is not None]}, the "
                        f"first had {[k for k, _ in signals if k in f]}; every part needs the same")
    for dataset, data in [*((images[n], v) for n, v in part.views.items()),
                          *((f[field], data) for field, data in signals if data is not None)]:
        if dataset.shape[1:] != data.shape[1:]:
            raise DataError(f"{path}: a part of the episode has `{dataset.name}` rows of shape {data.shape[1:]}, "
                            f"the first had {dataset.shape[1:]}; every part needs the same shapes")
        dataset.resize(stop, axis=0)
        dataset[start:stop] = data


def _qvel(part: Episode) -> np.ndarray | None:
    """The velocities to store: ACT's loader reads /observations/qvel beside qpos, so zeros stand in when none
    were recorded (a video-only episode stores neither)."""
    if part.qvel is not None or part.qpos is None:
        return part.qvel
    return np.zeros_like(part.qpos)


def read_episode(
    path: str | Path,
    instruction: str | None = None,
    embodiment: str | None = None,
    fps: float | None = None,
    cameras: Mapping[str, Any] | None = None,
    frames: Sequence[int] | None = None,
) -> Episode:
    """Load an episode file (only steps `frames` when given); views nothing feeds are black.

    `cameras` ({view: image dataset name or [names]}) says which stored camera feeds each view; by default
    the one named like the view or one of its aliases (`cam_high` for ALOHA's `top`).
    """
    return Hdf5Episode(Path(path), cameras).read(instruction, embodiment, fps, frames)


def read_episode_meta(path: str | Path) -> dict[str, Any]:
    """Steps, cameras, instruction (or None), fps and embodiment of an episode, without its images."""
    meta = dict(Hdf5Episode(Path(path)).meta())
    meta.pop("fps_from_file")
    meta["embodiment"] = meta["embodiment"] or "aloha"
    return meta


class Hdf5Episode(EpisodeRef):
    """An episode file in ACT's HDF5 layout (plus vidar's instruction / embodiment / fps attributes)."""

    def __init__(self, path: Path, options: SourceOptions | Mapping[str, Any] | None = None) -> None:
        super().__init__(options)
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"Hdf5Episode({str(self.path)!r})"

    @property
    def label(self) -> str:
        return str(self.path)

    def _load_meta(self) -> dict[str, Any]:
        with _reading(self.path) as f:
            return _meta(self.path, f)

    def read_views(self, keys: Sequence[str], order: Any) -> dict[str, np.ndarray]:
        with _reading(self.path) as f:
            return {key: _read_images(self.path, f, key, order) for key in keys}

    def read_signals(self, order: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        with _reading(self.path) as f:
            recorded = {QPOS: True, ACTION: True, QVEL: _attr(f, "qvel_recorded") is not False}
            return tuple(_read(f, field, order) if field in f and recorded[field] else None
                         for field in (QPOS, ACTION, QVEL))

    def fingerprint(self) -> str:
        stat = self.path.stat()
        return f"{self.path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"


def list_episodes(root: str | Path) -> list[Path]:
    """The *.hdf5 episode files in `root`, in natural order (episode_2 before episode_10)."""
    root = Path(root)
    hint = f"collect demonstrations with `python -m vidar collect out={root}` or set data.root"
    if not root.exists():
        raise DataError(f"data folder {root} does not exist; {hint}")
    if not root.is_dir():
        raise DataError(f"data folder {root} is not a folder; {hint}")
    files = sorted(root.glob("*.hdf5"), key=_natural_key)
    if not files:
        raise DataError(f"data folder {root} has no *.hdf5 episodes; {hint}")
    return files


def _natural_key(path: Path) -> list[Any]:
    """Sort key that orders embedded numbers by value."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


@contextmanager
def _reading(path: Path) -> Iterator[h5py.File]:
    """An HDF5 episode file open for reading; a missing, corrupt or truncated file is a DataError."""
    if not path.is_file():
        raise DataError(f"episode file {path} does not exist; check data.root or re-collect it")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(
            f"{path}: not a readable HDF5 file ({e}); it is corrupt or truncated, delete it and re-collect it"
        ) from e
    try:
        with f:
            yield f
    except OSError as e:
        raise DataError(f"{path}: cannot read the data ({e}); the file is corrupt, re-collect it") from e


def _attr(f: h5py.File, name: str) -> Any:
    """A root attribute as a Python value (bytes decoded), or None."""
    value = f.attrs.get(name)
    if isinstance(value, (bytes, np.bytes_)):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _meta(path: Path, f: h5py.File) -> dict[str, Any]:
    """Check the layout (required datasets and their lengths) and return the episode's metadata."""
    for field in (ACTION, QPOS, QVEL):
        if field in f and (not isinstance(f[field], h5py.Dataset) or f[field].ndim != 2):
            raise DataError(f"{path}: `{field}` must be a 2-D dataset [T, D]; this is not an ACT/vidar episode file")
    images = f.get(IMAGES)
    if not isinstance(images, h5py.Group) or len(images) == 0:
        raise DataError(f"{path}: no camera images under `{IMAGES}`; an episode needs at least one camera")
    if ACTION in f:
        steps = f[ACTION].shape[0]
    elif QPOS in f:
        raise DataError(f"{path}: has `{QPOS}` but no `{ACTION}`; record the actions (a video-only file stores "
                        "neither)")
    else:  # video only: the video model trains on it
        steps = next(iter(images.values())).shape[0]
    for field in (QPOS, QVEL):
        if field in f and f[field].shape[:1] != (steps,):
            raise DataError(
                f"{path}: dataset `{field}` has shape {f[field].shape} but `{ACTION}` has {steps} steps; "
                "the file is inconsistent, re-collect it"
            )
    for name, ds in images.items():
        if not isinstance(ds, h5py.Dataset):
            raise DataError(f"{path}: `{IMAGES}/{name}` is a group, not an image dataset; move it out of `{IMAGES}`")
        if ds.shape[:1] != (steps,):
            raise DataError(
                f"{path}: dataset `{IMAGES}/{name}` has {ds.shape[0]} frames but `{ACTION}` has {steps} steps; "
                "the file is inconsistent, re-collect it"
            )
    fps = _attr(f, "fps")
    embodiment = _attr(f, "embodiment")
    spec = None
    if _attr(f, "embodiment_spec"):
        try:
            spec = spec_from_dict(json.loads(_attr(f, "embodiment_spec")))
        except (ValueError, DataError) as e:
            raise DataError(f"{path}: attribute `embodiment_spec` is not an embodiment record ({e})") from None
    elif embodiment:
        try:
            get_embodiment(embodiment)
        except DataError as e:
            raise DataError(f"{path}: {e}") from None
    return {
        "num_steps": int(steps),
        "cameras": list(images.keys()),
        "image_shapes": {name: tuple(int(n) for n in ds.shape) for name, ds in images.items()},
        "instruction": _attr(f, "instruction"),
        "fps": float(fps) if fps is not None else ACT_FPS,
        "fps_from_file": fps is not None,
        "embodiment": spec or embodiment or None,
        "sim": _attr(f, "sim"),
        "state_dim": int(f[QPOS].shape[1]) if QPOS in f else None,
        "action_dim": int(f[ACTION].shape[1]) if ACTION in f else None,
    }


def _read_rows(ds: h5py.Dataset, order: Any) -> np.ndarray:
    """Rows `order` (a slice, or increasing unique indices) of `ds`, and no others.

    Each run of consecutive indices is read as one slice: h5py's fancy indexing of scattered rows costs
    about 100x more on a chunked image dataset, and a slice touches only the chunks (frames) it covers.
    """
    if isinstance(order, slice):
        return ds[order]
    order = np.asarray(order, dtype=np.int64)
    breaks = np.flatnonzero(np.diff(order) != 1) + 1
    runs = zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(order)]]))
    return np.concatenate([ds[int(order[a]) : int(order[b - 1]) + 1] for a, b in runs])


def _read(f: h5py.File, field: str, order: Any) -> np.ndarray:
    """Read rows `order` of a signal dataset as float32."""
    return np.asarray(_read_rows(f[field], order), dtype=np.float32)


def _read_images(path: Path, f: h5py.File, key: str, order: Any) -> np.ndarray:
    """Read frames of one camera; JPEG rows (aloha's compressed recorder) are decoded."""
    ds = f[IMAGES][key]
    data = _read_rows(ds, order)
    if ds.ndim == 4 and ds.shape[-1] == 3 and ds.dtype == np.uint8:
        return data
    if ds.ndim == 2 and ds.dtype == np.uint8 and _attr(f, "compress"):
        return np.stack([_decode_jpeg(row) for row in data])
    raise DataError(
        f"{path}: dataset `{IMAGES}/{key}` must be uint8 [T,H,W,3] (or JPEG rows with attribute compress), "
        f"got {ds.dtype} {ds.shape}"
    )


def _decode_jpeg(row: np.ndarray) -> np.ndarray:
    """Decode one zero-padded JPEG buffer into uint8 [H,W,3]."""
    from PIL import Image

    with Image.open(io.BytesIO(row.tobytes())) as im:
        return np.asarray(im.convert("RGB"))
