"""LeRobot's dataset layout: the file names and the metadata fields that both reading and writing use.

v2.0 / v2.1: one parquet and one mp4 per camera per episode, `meta/episodes.jsonl`, `meta/tasks.jsonl`
(v2.0 keeps video metadata under a feature's `video_info`, v2.1 under `info`).
v3.0: several episodes per parquet and per mp4, their offsets in `meta/episodes/chunk-*/file-*.parquet`,
tasks in `meta/tasks.parquet` (the task text is the table's index).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from vidar.embodiment import flat_names
from vidar.errors import DataError

log = logging.getLogger(__name__)

INFO = "meta/info.json"
VERSIONS = ("v2.0", "v2.1", "v3.0")
MAJORS = {"v2": "v2.1", "v3": "v3.0"}
"""Known major versions and the layout a newer minor of each is read as (with a warning)."""
IMAGE_PREFIX = "observation.images."
STATE, ACTION, VELOCITY = "observation.state", "action", "observation.velocity"
TIMESTAMP, FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX = "timestamp", "frame_index", "episode_index", "index", "task_index"

V2_EPISODES, V2_TASKS = "meta/episodes.jsonl", "meta/tasks.jsonl"
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

V3_EPISODES_DIR, V3_TASKS = "meta/episodes", "meta/tasks.parquet"
V3_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_CHUNKS_SIZE, V3_DATA_FILE_MB, V3_VIDEO_FILE_MB = 1000, 100, 200
"""LeRobot's defaults: files per chunk folder, and the size at which a new data / video file is started."""


def load_info(root: Path) -> dict[str, Any]:
    """meta/info.json of the dataset in `root`, with its version checked."""
    path = root / INFO
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} does not exist; {root} is not a LeRobot dataset (download it again, "
                        "or set data.format=hdf5 for ACT HDF5 files)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: not readable JSON ({e}); the file is corrupt, download the dataset again") from e
    if not isinstance(info, dict):
        raise DataError(f"{path}: must hold a JSON object, got {type(info).__name__}")
    version = info.get("codebase_version")
    major = str(version).split(".", 1)[0] if isinstance(version, str) else None
    if version not in VERSIONS and major in MAJORS and _minor(version) > _minor(MAJORS[major]):
        log.warning("%s: LeRobot codebase version %s is newer than the %s vidar knows; reading it with the %s "
                    "layout", path, version, MAJORS[major], MAJORS[major])
        info = {**info, "codebase_version": MAJORS[major]}
    elif version not in VERSIONS:
        raise DataError(
            f"{path}: LeRobot codebase version {version!r} is not supported (vidar reads {', '.join(VERSIONS)}); "
            "download a v3.0 revision of it or convert it with LeRobot's own conversion scripts "
            "(e.g. convert_dataset_v21_to_v30)"
        )
    for key in ("fps", "features"):
        if key not in info:
            raise DataError(f"{path}: has no `{key}`; the dataset's metadata is incomplete, download it again")
    if not isinstance(info["features"], dict) or not float(info["fps"]) > 0:
        raise DataError(f"{path}: `features` must be a mapping and `fps` positive, got {info['fps']!r}")
    return info


def _minor(version: str) -> int:
    """The minor number of `vX.Y` (-1 when it has none)."""
    try:
        return int(version.split(".", 1)[1])
    except (IndexError, ValueError):
        return -1


def vector_size(feature: dict[str, Any]) -> int:
    """Number of entries of a non-visual feature (shape [14] -> 14, [1] -> 1)."""
    size = 1
    for n in feature.get("shape") or [1]:
        size *= int(n)
    return size


def frame_size(key: str, feature: dict[str, Any]) -> tuple[int, int]:
    """(height, width) of a camera feature, whether its shape is [H, W, C] or, by its names, [C, H, W]."""
    shape, names = list(feature.get("shape") or []), flat_names(feature.get("names")) or []
    if len(shape) != 3:
        raise DataError(f"camera feature `{key}` has shape {shape}; expected [height, width, channels]")
    if names and names[0].startswith("channel"):
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


def video_info(feature: dict[str, Any]) -> dict[str, Any]:
    """A video feature's encoding metadata: `info` (v2.1, v3.0) or `video_info` (v2.0, the hub's converted sets)."""
    return dict(feature.get("info") or feature.get("video_info") or {})
