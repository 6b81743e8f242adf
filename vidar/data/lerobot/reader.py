"""Reading a local LeRobot dataset (codebase v2.0, v2.1 or v3.0) with pyarrow and PyAV.

`LeRobotFolder(root)` reads the metadata once; `episodes(indices)` checks, for the selected episodes only
(a partial download serves the episodes it holds), what can be checked without decoding: that every
declared feature is a column of their parquet files (with its size), that every camera's video exists
and, in v3.0, covers its episode. Each episode is then an `EpisodeRef` (`LeRobotEpisode`):
`observation.state` is the qpos, `action` the action (other feature names through `keys`, either may
be absent for a video-only dataset), `observation.velocity` the qvel when recorded, the robot the
embodiment info.json describes (`vidar.embodiment.from_lerobot_info`) unless the source names one, the episode's task the instruction, info.json's fps the rate. Frames are decoded
lazily, only the steps asked for, by the timestamps in the parquet (plus the episode's offset in a
v3.0 video file); an episode's signals are read once per process and kept in a small LRU.
"""

from __future__ import annotations

import functools
import io
import json
import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vidar.data.episode_ref import EpisodeRef, SourceOptions
from vidar.data.lerobot import layout as L
from vidar.data.lerobot.video import open_reader
from vidar.embodiment import EmbodimentSpec, from_lerobot_info, get_embodiment
from vidar.errors import DataError

log = logging.getLogger(__name__)

SIGNAL_CACHE = 64
"""Episodes whose state / action / timestamps each process keeps (a few KB each)."""


def _arrow() -> Any:
    """pyarrow (with its parquet and compute modules loaded), with a clear error when it is not installed."""
    try:
        import pyarrow
        import pyarrow.compute
        import pyarrow.parquet
    except ImportError:
        raise DataError("reading LeRobot datasets needs pyarrow: pip install 'pyarrow>=15,<27'") from None
    return pyarrow


@dataclass(frozen=True)
class EpisodeEntry:
    """Where one episode lives: its data file (and rows), each camera's video file and start time."""

    index: int
    length: int
    tasks: tuple[str, ...]
    data_file: str
    videos: dict[str, tuple[str, float, float | None]] = field(default_factory=dict)
    """{camera key: (video file, from_timestamp, to_timestamp or None)}, paths relative to the root."""


class LeRobotFolder:
    """A local LeRobot dataset: metadata, episodes, and their signals and frames on demand."""

    def __init__(self, root: str | Path, keys: dict[str, str | None] | None = None) -> None:
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise DataError(f"LeRobot dataset folder {self.root} does not exist; download it there or fix data.root")
        self.info = L.load_info(self.root)
        self.version = str(self.info["codebase_version"])
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        keys = dict(keys or {})
        self.signal_keys: dict[str, str | None] = {}
        for name, default in (("state", L.STATE), ("action", L.ACTION)):
            key = keys.get(name, default)
            if name in keys and key is not None and key not in self.features:
                raise DataError(f"{self.root / L.INFO}: declares no `{key}` feature (keys.{name}); its features are: "
                                f"{', '.join(self.features)}")
            self.signal_keys[name] = key if key in self.features else None
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        if not self.video_keys and not self.image_keys:
            raise DataError(f"{self.root / L.INFO}: declares no camera (no feature of dtype video or image); "
                            "vidar trains on camera frames")
        self.tasks = self._load_tasks()
        self.entries = self._load_episodes()
        declared = self.info.get("total_episodes")
        if declared is not None and int(declared) != len(self.entries):
            raise DataError(f"{self.root / L.INFO} declares {declared} episodes but the episode metadata lists "
                            f"{len(self.entries)}; the dataset is incomplete, download it again")
        self._checked: set[int] = set()
        self._signals: OrderedDict[tuple[int, int], dict[str, np.ndarray]] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_signals"] = OrderedDict()  # loader workers read their own
        return state

    @property
    def camera_keys(self) -> list[str]:
        """Every camera feature: videos, then images stored in the parquet."""
        return self.video_keys + self.image_keys

    @functools.cached_property
    def embodiment(self) -> EmbodimentSpec:
        """The robot info.json describes: the registered embodiment its `robot_type` names when that one's action
        size matches and one of its cameras is stored (the hub's ALOHA sets read as `aloha`), else the spec read
        from info.json (robot type, cameras, state and action names, fps)."""
        derived = from_lerobot_info(self.info, str(self.root / L.INFO), self.signal_keys["state"],
                                    self.signal_keys["action"], self.camera_keys, L.IMAGE_PREFIX)
        robot_type = str(self.info.get("robot_type") or "")
        try:
            named = get_embodiment(robot_type) if robot_type and ":" not in robot_type else None
        except DataError:
            named = None
        if named is not None and named.action_dim == derived.action_dim and named.state_dim == derived.state_dim:
            stored = set(self.camera_keys) | {k.removeprefix(L.IMAGE_PREFIX) for k in self.camera_keys}
            if any(name in stored for cam in named.cameras for name in (cam.name, *cam.aliases)):
                log.info("%s: robot_type %r is the registered embodiment %r", self.root, robot_type, named.name)
                return named
        return derived

    def episodes(self, indices: Sequence[int] | None = None,
                 options: SourceOptions | None = None) -> list[LeRobotEpisode]:
        """The episodes with `indices` (all by default) as EpisodeRefs, their files checked; an index out of range
        is a DataError. Only these episodes' files are looked at (a partial download serves the ones it has)."""
        by_index = {entry.index: i for i, entry in enumerate(self.entries)}
        wanted = list(by_index) if indices is None else list(indices)
        missing = [i for i in wanted if i not in by_index]
        if missing:
            known = sorted(by_index)
            span = f"{known[0]}-{known[-1]}" if known else "none"
            raise DataError(f"episode indices {missing} are out of range: {self.root / L.INFO} declares "
                            f"{len(known)} episodes ({span}); fix data.episodes (or the source's `episodes`)")
        selected = [self.entries[by_index[i]] for i in wanted]
        self._check_files(selected)
        return [LeRobotEpisode(self, by_index[i], options) for i in wanted]

    # ---- metadata -------------------------------------------------------------------------------------

    def _load_tasks(self) -> dict[int, str]:
        """{task_index: task text}."""
        if self.version == "v3.0":
            path = self.root / L.V3_TASKS
            table = self._read_table(path)
            names = table.column_names
            index_columns = [c for c in (table.schema.pandas_metadata or {}).get("index_columns", []) if isinstance(c, str)]
            text = next((c for c in ["task", "__index_level_0__", *index_columns] if c in names), None)
            if text is None or L.TASK_INDEX not in names:
                raise DataError(f"{path}: needs the task text (as its index or a `task` column) and `task_index`, "
                                f"has columns {names}; download the dataset again")
            return {int(i): str(t) for i, t in zip(table.column(L.TASK_INDEX).to_pylist(), table.column(text).to_pylist())}
        rows = self._read_jsonl(self.root / L.V2_TASKS)
        return {int(row["task_index"]): str(row["task"]) for row in rows}

    def _load_episodes(self) -> list[EpisodeEntry]:
        """Every episode's entry, in episode order."""
        entries = self._v3_episodes() if self.version == "v3.0" else self._v2_episodes()
        return sorted(entries, key=lambda e: e.index)

    def _v2_episodes(self) -> list[EpisodeEntry]:
        chunks = int(self.info.get("chunks_size") or L.V3_CHUNKS_SIZE)
        data_path = self.info.get("data_path") or L.V2_DATA_PATH
        video_path = self.info.get("video_path") or L.V2_VIDEO_PATH
        entries = []
        for row in self._read_jsonl(self.root / L.V2_EPISODES):
            index = int(row["episode_index"])
            names = {"episode_chunk": index // chunks, "episode_index": index}
            videos = {key: (video_path.format(video_key=key, **names), 0.0, None) for key in self.video_keys}
            entries.append(EpisodeEntry(index, int(row["length"]), tuple(row.get("tasks") or ()),
                                        data_path.format(**names), videos))
        return entries

    def _v3_episodes(self) -> list[EpisodeEntry]:
        folder = self.root / L.V3_EPISODES_DIR
        files = sorted(folder.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DataError(f"{folder} holds no episode metadata (chunk-*/file-*.parquet); download the dataset again")
        data_path = self.info.get("data_path") or L.V3_DATA_PATH
        video_path = self.info.get("video_path") or L.V3_VIDEO_PATH
        entries = []
        for path in files:
            table = self._read_table(path)
            names = set(table.column_names)
            needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
            for key in self.video_keys:
                needed += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp")]
            absent = [c for c in needed if c not in names]
            if absent:
                raise DataError(f"{path}: has no column(s) {absent}, which {self.root / L.INFO} implies; "
                                "the dataset's metadata is inconsistent, download it again")
            for row in table.select([c for c in table.column_names if not c.startswith("stats/")]).to_pylist():
                videos = {}
                for key in self.video_keys:
                    file = video_path.format(video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                             file_index=int(row[f"videos/{key}/file_index"]))
                    end = row.get(f"videos/{key}/to_timestamp")
                    videos[key] = (file, float(row[f"videos/{key}/from_timestamp"]), None if end is None else float(end))
                data = data_path.format(chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"]))
                entries.append(EpisodeEntry(int(row["episode_index"]), int(row["length"]),
                                            tuple(row.get("tasks") or ()), data, videos))
        return entries

    def _check_files(self, entries: Sequence[EpisodeEntry]) -> None:
        """The episodes' data files, with columns matching info.json, and each camera's video, present and long
        enough (each file once per process)."""
        for data_file in dict.fromkeys(e.data_file for e in entries if e.index not in self._checked):
            self._check_columns(self.root / data_file)
        for entry in entries:
            if entry.index in self._checked:
                continue
            for key, (file, start, end) in entry.videos.items():
                path = self.root / file
                if not path.is_file():
                    raise DataError(
                        f"{path} does not exist: {self.root / L.INFO} declares camera `{key}` but its video for episode "
                        f"{entry.index} is missing; download the dataset's videos again, or select the episodes you have "
                        "with data.episodes (or the source's `episodes`)"
                    )
                if end is not None and (end - start) * self.fps < entry.length - 0.5:
                    raise DataError(
                        f"{path}: episode {entry.index} spans {end - start:.3f} s of the video ({start:.3f}-{end:.3f} s) "
                        f"but has {entry.length} steps at {self.fps:g} fps ({entry.length / self.fps:.3f} s); the video is "
                        "shorter than its episode, re-encode it or drop the episode"
                    )
            self._checked.add(entry.index)

    def _check_columns(self, path: Path) -> None:
        """Every declared non-video feature is a column of `path`, with the declared number of entries."""
        pa = _arrow()
        if not path.is_file():
            raise DataError(f"{path} does not exist: the episode metadata points at it; download the dataset again")
        try:
            schema = pa.parquet.read_schema(path)
        except (OSError, pa.ArrowException) as e:
            raise DataError(f"{path}: not a readable parquet file ({e}); it is corrupt, download it again") from e
        for key, feature in self.features.items():
            if feature.get("dtype") == "video":
                continue
            if key not in schema.names:
                raise DataError(f"{path}: has no column `{key}`, which {self.root / L.INFO} declares; the parquet "
                                f"and info.json disagree (columns: {', '.join(schema.names)}), download the dataset again")
            kind = schema.field(key).type
            size = L.vector_size(feature)
            if pa.types.is_fixed_size_list(kind) and kind.list_size != size:
                raise DataError(f"{path}: column `{key}` holds {kind.list_size} entries per row but {self.root / L.INFO} "
                                f"declares shape {feature.get('shape')}; the parquet and info.json disagree")

    def _read_table(self, path: Path, **kwargs: Any) -> Any:
        """A parquet table; a missing or corrupt file is a DataError naming it."""
        pa = _arrow()
        if not path.is_file():
            raise DataError(f"{path} does not exist; the LeRobot dataset in {self.root} is incomplete, download it again")
        try:
            return pa.parquet.read_table(path, **kwargs)
        except (OSError, pa.ArrowException) as e:
            raise DataError(f"{path}: not a readable parquet file ({e}); it is corrupt, download it again") from e

    @staticmethod
    def _read_jsonl(path: Path) -> list[dict[str, Any]]:
        """The JSON objects of a .jsonl file, one per line."""
        try:
            lines = path.read_text().splitlines()
        except FileNotFoundError:
            raise DataError(f"{path} does not exist; the LeRobot dataset is incomplete, download it again") from None
        rows = []
        for number, line in enumerate(lines, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise DataError(f"{path}:{number}: not a JSON object ({e}); the file is corrupt") from e
        return rows

    # ---- episodes' contents ---------------------------------------------------------------------------

    def task(self, entry: EpisodeEntry) -> str:
        """The episode's task text (its first task), from the episode metadata or its first frame's task_index."""
        if entry.tasks:
            return str(entry.tasks[0])
        first = int(self.signals(entry)["task_index"][0])
        if first not in self.tasks:
            raise DataError(f"{self.root}: episode {entry.index} uses task_index {first}, which the tasks file lacks")
        return self.tasks[first]

    def signals(self, entry: EpisodeEntry) -> dict[str, np.ndarray]:
        """The episode's rows in frame order: state, action, velocity (when recorded), timestamp, task_index."""
        key = (os.getpid(), entry.index)
        cached = self._signals.get(key)
        if cached is not None:
            self._signals.move_to_end(key)
            return cached
        signals = self._read_signals(entry)
        self._signals[key] = signals
        while len(self._signals) > SIGNAL_CACHE:
            self._signals.popitem(last=False)
        return signals

    def _read_signals(self, entry: EpisodeEntry) -> dict[str, np.ndarray]:
        path = self.root / entry.data_file
        state, action = self.signal_keys["state"], self.signal_keys["action"]
        wanted = [state, action, L.VELOCITY if state == L.STATE else None, L.TIMESTAMP, L.FRAME_INDEX,
                  L.EPISODE_INDEX, L.TASK_INDEX]
        columns = [c for c in dict.fromkeys(wanted) if c is not None and c in self.features]
        filters = [(L.EPISODE_INDEX, "=", entry.index)] if L.EPISODE_INDEX in self.features else None
        table = self._read_table(path, columns=columns, filters=filters)
        if table.num_rows != entry.length:
            raise DataError(f"{path}: holds {table.num_rows} rows of episode {entry.index} but the episode metadata "
                            f"says {entry.length}; the dataset is inconsistent, download it again")
        if L.FRAME_INDEX in columns:
            order = np.argsort(np.asarray(table.column(L.FRAME_INDEX).to_numpy(zero_copy_only=False)), kind="stable")
            table = table.take(order)
        out = {name: _vectors(path, table, key, L.vector_size(self.features[key]))
               for name, key in (("state", state), ("action", action), ("velocity", L.VELOCITY)) if key in columns}
        if L.TIMESTAMP in columns:
            out["timestamp"] = _vectors(path, table, L.TIMESTAMP, 1)[:, 0].astype(np.float64)
        else:
            out["timestamp"] = np.arange(entry.length) / self.fps
        out["task_index"] = (_vectors(path, table, L.TASK_INDEX, 1)[:, 0].astype(np.int64) if L.TASK_INDEX in columns
                             else np.zeros(entry.length, np.int64))
        return out

    def frames(self, entry: EpisodeEntry, key: str, steps: np.ndarray) -> np.ndarray:
        """uint8 [N, H, W, 3] frames of camera `key` at sorted unique `steps` of the episode."""
        timestamps = self.signals(entry)["timestamp"][steps]
        if key in entry.videos:
            file, start, _ = entry.videos[key]
            return open_reader(self.root / file).frames(start + timestamps)
        return self._images(entry, key, steps)

    def _images(self, entry: EpisodeEntry, key: str, steps: np.ndarray) -> np.ndarray:
        """Frames of an image feature (PNG/JPEG bytes in the parquet)."""
        from PIL import Image

        path = self.root / entry.data_file
        columns = [key, L.FRAME_INDEX] if L.FRAME_INDEX in self.features else [key]
        table = self._read_table(path, columns=columns, filters=[(L.EPISODE_INDEX, "=", entry.index)])
        if L.FRAME_INDEX in columns:
            table = table.take(np.argsort(table.column(L.FRAME_INDEX).to_numpy(zero_copy_only=False), kind="stable"))
        cells = table.column(key).take(steps).to_pylist()
        out = []
        for step, cell in zip(steps.tolist(), cells):
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            if not data:
                raise DataError(f"{path}: image `{key}` of episode {entry.index} step {step} has no bytes (only a "
                                "path); vidar reads images embedded in the parquet")
            with Image.open(io.BytesIO(data)) as image:
                out.append(np.asarray(image.convert("RGB")))
        return np.stack(out)

    def fingerprint(self, entry: EpisodeEntry) -> str:
        """The episode's files with their sizes and mtimes."""
        files = [entry.data_file, *(file for file, _, _ in entry.videos.values())]
        stamps = []
        for file in files:
            stat = (self.root / file).stat()
            stamps.append(f"{file}:{stat.st_size}:{stat.st_mtime_ns}")
        return f"{self.root.resolve()}#{entry.index}:" + ",".join(stamps)


class LeRobotEpisode(EpisodeRef):
    """One episode of a LeRobot dataset."""

    camera_prefix = L.IMAGE_PREFIX

    def __init__(self, folder: LeRobotFolder, position: int, options: SourceOptions | None = None) -> None:
        super().__init__(options)
        self.folder, self.position = folder, position

    @property
    def entry(self) -> EpisodeEntry:
        return self.folder.entries[self.position]

    def __repr__(self) -> str:
        return f"LeRobotEpisode({str(self.folder.root)!r}, {self.entry.index})"

    @property
    def label(self) -> str:
        return f"{self.folder.root} episode {self.entry.index}"

    def _load_meta(self) -> dict[str, Any]:
        entry, folder = self.entry, self.folder
        shapes = {key: (entry.length, *L.frame_size(key, folder.features[key]), 3) for key in folder.camera_keys}
        return {
            "num_steps": entry.length, "cameras": folder.camera_keys, "image_shapes": shapes,
            "instruction": folder.task(entry), "fps": folder.fps, "fps_from_file": True, "embodiment": None,
            "sim": None, **{f"{name}_dim": None if key is None else L.vector_size(folder.features[key])
                            for name, key in folder.signal_keys.items()},
        }

    def data_embodiment(self, default: str | EmbodimentSpec | None) -> EmbodimentSpec:
        """The source's embodiment when it names one, else the robot the dataset's info.json describes."""
        return get_embodiment(default) if default is not None else self.folder.embodiment

    def read_views(self, keys: Sequence[str], order: Any) -> dict[str, np.ndarray]:
        steps = np.arange(self.entry.length)[order]
        return {key: self.folder.frames(self.entry, key, steps) for key in keys}

    def read_signals(self, order: Any) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        signals = self.folder.signals(self.entry)
        return tuple(None if signals.get(k) is None else signals[k][order] for k in ("state", "action", "velocity"))

    def fingerprint(self) -> str:
        return self.folder.fingerprint(self.entry)


def _vectors(path: Path, table: Any, key: str, size: int) -> np.ndarray:
    """Column `key` as float32 [rows, size], whether stored as fixed-size lists, plain lists or scalars."""
    pa = _arrow()
    column = table.column(key).combine_chunks()
    kind = column.type
    if pa.types.is_fixed_size_list(kind) or pa.types.is_list(kind) or pa.types.is_large_list(kind):
        if column.null_count:
            raise DataError(f"{path}: column `{key}` has empty rows; the dataset is corrupt, download it again")
        lengths = np.asarray(pa.compute.list_value_length(column).to_numpy(zero_copy_only=False))
        if lengths.size and (lengths != size).any():
            bad = int(lengths[lengths != size][0])
            raise DataError(f"{path}: column `{key}` has rows of {bad} entries but info.json declares {size}; "
                            "the parquet and info.json disagree")
        values = np.asarray(column.flatten().to_numpy(zero_copy_only=False))
    else:
        if size != 1:
            raise DataError(f"{path}: column `{key}` holds one number per row but info.json declares {size}")
        values = np.asarray(column.to_numpy(zero_copy_only=False))
    return values.astype(np.float64 if key == L.TIMESTAMP else np.float32).reshape(len(column), size)
