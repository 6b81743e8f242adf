"""Episodes on disk in ACT's HDF5 layout, plus vidar's attributes (instruction, embodiment, fps)."""

from __future__ import annotations

import io
import logging
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from vidar.atomic import atomic_path
from vidar.data.embodiment import get_embodiment
from vidar.data.episode import Episode
from vidar.errors import DataError

log = logging.getLogger(__name__)

IMAGES = "/observations/images"
QPOS = "/observations/qpos"
QVEL = "/observations/qvel"
ACTION = "/action"
ACT_FPS = 50.0


def write_episode(path: str | Path, episode: Episode, compress: bool = True) -> Path:
    """Write `episode` to `path` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    episode.validate(str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, fsync=True) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["sim"] = True
            f.attrs["instruction"] = episode.instruction
            f.attrs["embodiment"] = episode.embodiment
            f.attrs["fps"] = float(episode.fps)
            images = f.create_group(IMAGES)
            for name, view in episode.views.items():
                images.create_dataset(
                    name,
                    data=view,
                    chunks=(1, *view.shape[1:]),
                    compression="gzip" if compress else None,
                    compression_opts=4 if compress else None,
                )
            qvel = episode.qvel if episode.qvel is not None else np.zeros_like(episode.qpos)
            f.create_dataset(QPOS, data=episode.qpos)
            f.create_dataset(QVEL, data=qvel.astype(np.float32))
            f.create_dataset(ACTION, data=episode.action)
    return path


def read_episode(
    path: str | Path,
    instruction: str | None = None,
    embodiment: str | None = None,
    fps: float | None = None,
    cameras: list[str] | None = None,
    frames: Sequence[int] | None = None,
) -> Episode:
    """Load an episode; missing cameras become black, `frames` (indices) loads only those steps."""
    path = Path(path)
    with _open(path) as f:
        try:
            meta = _meta(path, f, embodiment)
            inst = meta["instruction"] if meta["instruction"] is not None else instruction
            if inst is None:
                raise DataError(
                    f"{path}: no `instruction` attribute (files from ACT's recorder have none); "
                    "set data.instruction (or the source's `instruction`) to the task text"
                )
            names = list(cameras) if cameras is not None else list(get_embodiment(meta["embodiment"]).camera_names)
            found = _match_cameras(path, f, names, meta["embodiment"])
            order, inverse = _frame_selection(path, frames, meta["num_steps"])
            views = {}
            for name in names:
                key = found.get(name)
                views[name] = _read_images(path, f, key, order)[inverse] if key else None
            ref = next(v for v in views.values() if v is not None)
            views = {n: v if v is not None else np.zeros_like(ref) for n, v in views.items()}
            qvel = _read(f, QVEL, order)[inverse] if QVEL in f else None
            episode = Episode(
                views=views,
                qpos=_read(f, QPOS, order)[inverse],
                action=_read(f, ACTION, order)[inverse],
                instruction=inst,
                embodiment=meta["embodiment"],
                fps=meta["fps"] if fps is None or meta["fps_from_file"] else float(fps),
                qvel=qvel,
            )
        except OSError as e:
            raise DataError(f"{path}: cannot read the data ({e}); the file is corrupt, re-collect it") from e
    return episode.validate(str(path))


def read_episode_meta(path: str | Path) -> dict[str, Any]:
    """Steps, cameras, instruction (or None), fps and embodiment of an episode, without its images."""
    path = Path(path)
    with _open(path) as f:
        try:
            meta = _meta(path, f, None)
        except OSError as e:
            raise DataError(f"{path}: cannot read the data ({e}); the file is corrupt, re-collect it") from e
    meta.pop("fps_from_file")
    return meta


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


def _open(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, turning a missing or corrupt file into DataError."""
    if not path.is_file():
        raise DataError(f"episode file {path} does not exist; check data.root or re-collect it")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DataError(
            f"{path}: not a readable HDF5 file ({e}); it is corrupt or truncated, delete it and re-collect it"
        ) from e


def _attr(f: h5py.File, name: str) -> Any:
    """A root attribute as a Python value (bytes decoded), or None."""
    value = f.attrs.get(name)
    if isinstance(value, (bytes, np.bytes_)):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _meta(path: Path, f: h5py.File, embodiment: str | None) -> dict[str, Any]:
    """Check the layout (required datasets and their lengths) and return the episode's metadata."""
    for field in (ACTION, QPOS):
        if field not in f or not isinstance(f[field], h5py.Dataset):
            raise DataError(f"{path}: missing dataset `{field}`; this is not a complete ACT/vidar episode file")
    steps = f[ACTION].shape[0] if f[ACTION].ndim == 2 else None
    if steps is None:
        raise DataError(f"{path}: dataset `{ACTION}` must be 2-D [T, D], got shape {f[ACTION].shape}")
    for field in (QPOS, QVEL):
        if field in f and f[field].shape[:1] != (steps,):
            raise DataError(
                f"{path}: dataset `{field}` has shape {f[field].shape} but `{ACTION}` has {steps} steps; "
                "the file is inconsistent, re-collect it"
            )
    images = f.get(IMAGES)
    if not isinstance(images, h5py.Group) or len(images) == 0:
        raise DataError(f"{path}: no camera images under `{IMAGES}`; an episode needs at least one camera")
    for name, ds in images.items():
        if not isinstance(ds, h5py.Dataset):
            raise DataError(f"{path}: `{IMAGES}/{name}` is a group, not an image dataset; move it out of `{IMAGES}`")
        if ds.shape[:1] != (steps,):
            raise DataError(
                f"{path}: dataset `{IMAGES}/{name}` has {ds.shape[0]} frames but `{ACTION}` has {steps} steps; "
                "the file is inconsistent, re-collect it"
            )
    fps = _attr(f, "fps")
    name = _attr(f, "embodiment") or embodiment or "aloha"
    try:
        get_embodiment(name)
    except DataError as e:
        raise DataError(f"{path}: {e}") from None
    return {
        "num_steps": int(steps),
        "cameras": list(images.keys()),
        "image_shapes": {name: tuple(int(n) for n in ds.shape) for name, ds in images.items()},
        "instruction": _attr(f, "instruction"),
        "fps": float(fps) if fps is not None else ACT_FPS,
        "fps_from_file": fps is not None,
        "embodiment": name,
    }


def _match_cameras(path: Path, f: h5py.File, names: list[str], embodiment: str) -> dict[str, str]:
    """Map requested camera names to image datasets (by name or the embodiment's aliases)."""
    keys = list(f[IMAGES].keys())
    spec = get_embodiment(embodiment)
    found = {}
    for name in names:
        cam = next((c for c in spec.cameras if c.name == name), None)
        key = next((k for k in keys if (cam.matches(k) if cam else k == name)), None)
        if key is not None:
            found[name] = key
    if not found:
        raise DataError(
            f"{path}: none of the cameras {', '.join(names)} is in `{IMAGES}` (it has: {', '.join(keys)}); "
            "rename the datasets or pass cameras=[...]"
        )
    missing = [n for n in names if n not in found]
    if missing:
        log.debug("%s: cameras %s are missing and become black frames", path, ", ".join(missing))
    return found


def _frame_selection(path: Path, frames: Sequence[int] | None, steps: int) -> tuple[Any, Any]:
    """Increasing unique indices to read, and how to expand them back to the requested order."""
    if frames is None:
        return slice(None), slice(None)
    idx = np.asarray(frames, dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= steps:
        raise DataError(f"{path}: requested frames must be non-empty indices in [0, {steps}), got {list(frames)}")
    order, inverse = np.unique(idx, return_inverse=True)
    return order, inverse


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
