"""Writing a LeRobot dataset of codebase v3.0 (what LeRobot's own tools read), episode by episode.

Episodes are appended to the current data parquet (one row group each) and to each camera's current
mp4 (one continuous stream, so an episode's `from_timestamp` is the frames before it / fps) until a file
passes its size limit; then the next file starts (file index, and chunk folder every `chunks_size`
files). Frames arrive in parts, so a long full-size episode is never in memory whole. `finish` writes
the metadata: info.json, tasks.parquet (the task text as the index, as pandas writes it), the episodes
table and stats.json.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vidar.data.lerobot import layout as L
from vidar.data.lerobot.video import VideoWriter
from vidar.errors import DataError

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
"""The quantiles LeRobot records for vector features (its QUANTILES normalisation, pi0.5's default, needs them)."""


class _Stats:
    """Running min / max / mean / std of a feature over rows (vectors, or image channels in [0, 1]).

    With `quantiles`, the rows are kept too (vectors only: a few floats per step) for LeRobot's q01...q99.
    """

    def __init__(self, quantiles: bool = False) -> None:
        self.count, self.sum, self.sq, self.min, self.max = 0, None, None, None, None
        self.rows: list[np.ndarray] | None = [] if quantiles else None

    def add(self, rows: np.ndarray, axes: tuple[int, ...] = (0,)) -> None:
        """Count `rows`, reduced over `axes` (the rows; for images also height and width)."""
        if self.rows is not None:
            self.rows.append(rows.astype(np.float32))
        x = rows.astype(np.float64)
        n = int(np.prod([x.shape[a] for a in axes]))
        self._combine(n, x.sum(axes), (x * x).sum(axes), x.min(axes), x.max(axes))

    def merge(self, other: _Stats) -> None:
        """Count everything `other` counted."""
        if other.sum is not None:
            self._combine(other.count, other.sum, other.sq, other.min, other.max)
        if self.rows is not None and other.rows is not None:
            self.rows.extend(other.rows)

    def _combine(self, n: int, total: np.ndarray, sq: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
        if self.sum is None:
            self.sum, self.sq, self.min, self.max = total, sq, low, high
        else:
            self.sum, self.sq = self.sum + total, self.sq + sq
            self.min, self.max = np.minimum(self.min, low), np.maximum(self.max, high)
        self.count += n

    def as_dict(self, shape: tuple[int, ...] = ()) -> dict[str, list]:
        mean = self.sum / self.count
        std = np.sqrt(np.maximum(self.sq / self.count - mean * mean, 0.0))
        values = {"min": self.min, "max": self.max, "mean": mean, "std": std}
        if self.rows is not None:
            rows = np.concatenate(self.rows)
            values |= {name: np.quantile(rows, q, axis=0) for name, q in QUANTILES.items()}
        out = {k: np.asarray(v).reshape(shape or np.shape(v)).tolist() for k, v in values.items()}
        return out | {"count": [self.count]}


class _Files:
    """Chunk and file indices of one stream of files (data, or one camera's videos)."""

    def __init__(self, chunks_size: int) -> None:
        self.chunks_size, self.chunk, self.file, self.started = chunks_size, 0, 0, False

    def next(self) -> tuple[int, int]:
        """The indices of the next file to start."""
        if self.started:
            self.file += 1
            if self.file == self.chunks_size:
                self.chunk, self.file = self.chunk + 1, 0
        self.started = True
        return self.chunk, self.file


class LeRobotWriter:
    """A new LeRobot v3.0 dataset in `root` (which must not hold one yet)."""

    def __init__(
        self,
        root: str | Path,
        fps: float,
        cameras: Mapping[str, tuple[int, int]],
        action_names: list[str],
        robot_type: str = "aloha",
        velocity: bool = True,
        codec: str = "libsvtav1",
        crf: int | None = 30,
        gop: int = 2,
        chunks_size: int = L.V3_CHUNKS_SIZE,
        data_files_size_in_mb: float = L.V3_DATA_FILE_MB,
        video_files_size_in_mb: float = L.V3_VIDEO_FILE_MB,
        state_names: list[str] | None = None,
    ) -> None:
        import pyarrow as pa

        self.pa = pa
        self.root = Path(root)
        if (self.root / L.INFO).exists():
            raise DataError(f"{self.root} already holds a LeRobot dataset; write into a new folder")
        if not cameras:
            raise DataError("a LeRobot dataset needs at least one camera")
        if chunks_size < 1 or data_files_size_in_mb <= 0 or video_files_size_in_mb <= 0:
            raise DataError("chunks_size and the file size limits must be positive")
        self.fps, self.cameras, self.names = float(fps), dict(cameras), list(action_names)
        self.state_names = list(action_names if state_names is None else state_names)
        self.signal_names = {L.STATE: self.state_names, L.ACTION: self.names,
                             **({L.VELOCITY: self.state_names} if velocity else {})}
        self.robot_type, self.velocity = robot_type, velocity
        self.codec, self.crf, self.gop = codec, crf, gop
        self.chunks_size = chunks_size
        self.data_limit, self.video_limit = data_files_size_in_mb * 2**20, video_files_size_in_mb * 2**20
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.frames_total = 0
        self.stats = {**{key: _Stats(quantiles=True) for key in self._numeric_keys()},
                      **{key: _Stats() for key in self.cameras}}
        self._data_files = _Files(chunks_size)
        self._data: Any = None  # the open ParquetWriter
        self._data_bytes = 0
        self._data_at = (0, 0)
        self._video_files = {key: _Files(chunks_size) for key in self.cameras}
        self._videos: dict[str, VideoWriter] = {}
        self._video_at: dict[str, tuple[int, int]] = {}
        self.video_info: dict[str, dict[str, Any]] = {}

    def _numeric_keys(self) -> list[str]:
        return [L.STATE, L.ACTION, *([L.VELOCITY] if self.velocity else [])]

    def _vector(self, size: int) -> Any:
        return self.pa.list_(self.pa.float32(), size)

    def _schema(self) -> Any:
        pa = self.pa
        fields = [(key, self._vector(len(self.signal_names[key]))) for key in self._numeric_keys()]
        fields += [(L.TIMESTAMP, pa.float32()), (L.FRAME_INDEX, pa.int64()), (L.EPISODE_INDEX, pa.int64()),
                   (L.INDEX, pa.int64()), (L.TASK_INDEX, pa.int64())]
        return pa.schema(fields)

    def add_episode(
        self,
        task: str,
        qpos: np.ndarray,
        action: np.ndarray,
        qvel: np.ndarray | None,
        frame_parts: Iterable[Mapping[str, np.ndarray]],
    ) -> int:
        """Append one episode: its signals [T, D] and its frames as consecutive parts {camera: uint8 [n,H,W,3]}."""
        length, dim = action.shape
        if dim != len(self.names) or qpos.shape != (length, len(self.state_names)):
            raise DataError(f"an episode's qpos / action have shapes {qpos.shape} / {action.shape}; this dataset "
                            f"stores {len(self.state_names)} / {len(self.names)} entries per step")
        if self.velocity and qvel is None:
            raise DataError("this dataset stores observation.velocity but an episode has none; write it with "
                            "velocity=False, or record the velocities")
        index = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        row: dict[str, Any] = {"episode_index": index, "tasks": [task], "length": length}
        starts = {key: self._video_for(key) for key in self.cameras}
        written = 0
        episode_stats = {key: _Stats() for key in self.cameras}
        for part in frame_parts:
            if set(part) != set(self.cameras):
                raise DataError(f"episode {index}: a part has cameras {sorted(part)}, the dataset {sorted(self.cameras)}")
            n = {len(frames) for frames in part.values()}
            if len(n) != 1:
                raise DataError(f"episode {index}: the cameras of a part hold different numbers of frames {sorted(n)}")
            for key, frames in part.items():
                if frames.shape[1:] != (*self.cameras[key], 3) or frames.dtype != np.uint8:
                    raise DataError(f"episode {index}: camera `{key}` frames are {frames.dtype} {frames.shape[1:]}, "
                                    f"the dataset's are uint8 {(*self.cameras[key], 3)}")
                self._videos[key].write(frames)
                episode_stats[key].add(frames / 255.0, axes=(0, 1, 2))
            written += n.pop()
        if written != length:
            raise DataError(f"episode {index}: {written} frames for {length} steps; every camera needs one per step")
        for key in self.cameras:
            (chunk, file), begin = self._video_at[key], starts[key]
            row |= {f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": begin, f"videos/{key}/to_timestamp": begin + length / self.fps}
        signals = {L.STATE: qpos, L.ACTION: action, **({L.VELOCITY: qvel} if self.velocity else {})}
        row |= self._write_rows(index, task_index, signals, length)
        for key, values in signals.items():
            stats = _Stats(quantiles=True)
            stats.add(values)
            self.stats[key].merge(stats)
            row |= {f"stats/{key}/{name}": value for name, value in stats.as_dict().items()}
        for key, stats in episode_stats.items():
            self.stats[key].merge(stats)
            row |= {f"stats/{key}/{name}": value for name, value in stats.as_dict((3, 1, 1)).items()}
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        self.episodes.append(row)
        for key in self.cameras:
            if self._videos[key].bytes >= self.video_limit:
                self._close_video(key)
        return index

    def _video_for(self, key: str) -> float:
        """Open the camera's current video file if needed; the time this episode starts at in it."""
        if key not in self._videos:
            self._video_at[key] = self._video_files[key].next()
            chunk, file = self._video_at[key]
            path = self.root / L.V3_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            self._videos[key] = VideoWriter(path, self.fps, *self.cameras[key], codec=self.codec, crf=self.crf, gop=self.gop)
        return self._videos[key].frames / self.fps

    def _close_video(self, key: str) -> None:
        writer = self._videos.pop(key)
        self.video_info.setdefault(key, writer.info())
        writer.close()

    def _write_rows(self, index: int, task_index: int, signals: dict[str, np.ndarray], length: int) -> dict[str, Any]:
        """Append the episode's rows to the current data file; its data/* and dataset_*_index entries."""
        pa, pq = self.pa, _parquet()
        if self._data is None:
            self._data_at = self._data_files.next()
            chunk, file = self._data_at
            path = self.root / L.V3_DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data, self._data_bytes = pq.ParquetWriter(path, self._schema()), 0
        steps = np.arange(length)
        columns = [pa.FixedSizeListArray.from_arrays(pa.array(v.astype(np.float32).reshape(-1)), v.shape[1])
                   for v in signals.values()]
        columns += [pa.array((steps / self.fps).astype(np.float32)), pa.array(steps, pa.int64()),
                    pa.array(np.full(length, index), pa.int64()), pa.array(self.frames_total + steps, pa.int64()),
                    pa.array(np.full(length, task_index), pa.int64())]
        table = pa.Table.from_arrays(columns, schema=self._schema())
        self._data.write_table(table)
        self._data_bytes += table.nbytes
        first = self.frames_total
        self.frames_total += length
        chunk, file = self._data_at
        if self._data_bytes >= self.data_limit:
            self._data.close()
            self._data = None
        return {"data/chunk_index": chunk, "data/file_index": file,
                "dataset_from_index": first, "dataset_to_index": first + length}

    def finish(self) -> Path:
        """Close the files and write the metadata; the dataset is then complete."""
        pa, pq = self.pa, _parquet()
        if not self.episodes:
            raise DataError(f"{self.root}: no episodes were written")
        if self._data is not None:
            self._data.close()
            self._data = None
        for key in list(self._videos):
            self._close_video(key)
        meta = self.root / L.V3_EPISODES_PATH.format(chunk_index=0, file_index=0)
        meta.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), meta)
        tasks = sorted(self.tasks, key=self.tasks.get)
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in tasks], pa.int64()),
                          "__index_level_0__": pa.array(tasks, pa.string())})
        pandas = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None}]}
        pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas).encode()}), self.root / L.V3_TASKS)
        stats = {key: s.as_dict((3, 1, 1) if key in self.cameras else ()) for key, s in self.stats.items()}
        (self.root / "meta/stats.json").write_text(json.dumps(stats, indent=4))
        (self.root / L.INFO).write_text(json.dumps(self._info(), indent=4))
        return self.root

    def _info(self) -> dict[str, Any]:
        features: dict[str, Any] = {key: {"dtype": "float32", "shape": [len(self.signal_names[key])],
                                          "names": self.signal_names[key]} for key in self._numeric_keys()}
        for key, (h, w) in self.cameras.items():
            features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                             "info": self.video_info.get(key, {})}
        features |= {L.TIMESTAMP: {"dtype": "float32", "shape": [1], "names": None},
                     **{key: {"dtype": "int64", "shape": [1], "names": None}
                        for key in (L.FRAME_INDEX, L.EPISODE_INDEX, L.INDEX, L.TASK_INDEX)}}
        return {
            "codebase_version": "v3.0", "robot_type": self.robot_type, "total_episodes": len(self.episodes),
            "total_frames": self.frames_total, "total_tasks": len(self.tasks), "chunks_size": self.chunks_size,
            "data_files_size_in_mb": _number(self.data_limit / 2**20),
            "video_files_size_in_mb": _number(self.video_limit / 2**20), "fps": _number(self.fps),
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": L.V3_DATA_PATH, "video_path": L.V3_VIDEO_PATH, "features": features,
        }


def _number(value: float) -> int | float:
    """50.0 as 50 (LeRobot's info.json holds integers where it can)."""
    return int(value) if float(value).is_integer() else float(value)


def _parquet() -> Any:
    import pyarrow.parquet

    return pyarrow.parquet
