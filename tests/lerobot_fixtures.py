"""LeRobot datasets written by the tests, straight from LeRobot's documented layout (not through vidar).

Every value is a known function of episode and frame (`state_of`, `frame_of`), so a reader's output can
be checked exactly (tables) or within compression error (frames). Variants follow what real folders
hold: v2.0 / v2.1 / v3.0, several chunks and files, several tasks, names as {"motors": [...]}, video
metadata under `video_info`, a `next.done` column, tasks.parquet with a named or unnamed index, vector
columns as fixed-size or plain lists.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import av

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ALOHA_NAMES = [f"{side}_{joint}" for side in ("left", "right")
               for joint in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]
TASKS = ["pick the cube", "insert the peg"]


def state_of(episode: int, t: int, dim: int = 14) -> np.ndarray:
    """observation.state of step t of an episode: float32 [dim]."""
    return (episode * 100 + t + np.arange(dim) / 100).astype(np.float32)


def action_of(episode: int, t: int, dim: int = 14) -> np.ndarray:
    """action of step t: the state + 0.5."""
    return state_of(episode, t, dim) + np.float32(0.5)


class Robot:
    """What a fixture dataset's robot looks like: signal size and names (flat, {"motors": ...} or nested
    [[...]]), the keys of state and action (None: not stored), and info.json's robot_type."""

    def __init__(self, dim: int = 14, names: list[str] | None = None, form: str = "flat", robot_type: str = "aloha",
                 state_key: str | None = "observation.state", action_key: str | None = "action") -> None:
        self.dim, self.robot_type = dim, robot_type
        self.names = names or (ALOHA_NAMES if dim == 14 else [f"joint_{i}" for i in range(dim)])
        self.form, self.state_key, self.action_key = form, state_key, action_key

    def feature_names(self) -> Any:
        return {"flat": self.names, "motors": {"motors": self.names}, "nested": [self.names]}[self.form]


ALOHA = Robot()


def frame_of(episode: int, t: int, camera: int, height: int, width: int) -> np.ndarray:
    """A smooth uint8 [H, W, 3] picture that differs per episode, step and camera (small compression error)."""
    y, x = np.mgrid[:height, :width]
    base = 30 + (13 * episode + 2 * t + 17 * camera) % 80 + (40 * x) // width + (40 * y) // height
    return np.stack([base + 30 * c for c in range(3)], axis=-1).astype(np.uint8)


def _vector_type(plain_lists: bool, size: int) -> pa.DataType:
    return pa.list_(pa.float32()) if plain_lists else pa.list_(pa.float32(), size)


def _features(cameras: dict[str, tuple[int, int]], fps: int, motors: bool, video_key: str, next_done: bool,
              codec: str, robot: Robot = ALOHA) -> dict[str, Any]:
    names = {"motors": robot.names} if motors else robot.feature_names()
    features: dict[str, Any] = {key: {"dtype": "float32", "shape": [robot.dim], "names": names}
                                for key in (robot.state_key, robot.action_key) if key is not None}
    for key, (h, w) in cameras.items():
        features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                         video_key: {"video.fps": float(fps), "video.height": h, "video.width": w,
                                     "video.codec": "av1" if codec == "libsvtav1" else "h264",
                                     "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "has_audio": False}}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    if next_done:
        features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
    return features


def _rows(episodes: list[tuple[int, int, int]], plain_lists: bool, next_done: bool, fps: int,
          robot: Robot = ALOHA) -> pa.Table:
    """Data rows of (episode, length, first global index) triples."""
    state, action, ts, frame, ep, index, task, done = [], [], [], [], [], [], [], []
    for e, length, first in episodes:
        for t in range(length):
            state.append(state_of(e, t, robot.dim).tolist())
            action.append(action_of(e, t, robot.dim).tolist())
            ts.append(t / fps)
            frame.append(t)
            ep.append(e)
            index.append(first + t)
            task.append(task_of(e))
            done.append(t == length - 1)
    columns = {
        **({robot.state_key: pa.array(state, _vector_type(plain_lists, robot.dim))} if robot.state_key else {}),
        **({robot.action_key: pa.array(action, _vector_type(plain_lists, robot.dim))} if robot.action_key else {}),
        "timestamp": pa.array(ts, pa.float32()), "frame_index": pa.array(frame, pa.int64()),
        "episode_index": pa.array(ep, pa.int64()), "index": pa.array(index, pa.int64()),
        "task_index": pa.array(task, pa.int64()),
    }
    if next_done:
        columns["next.done"] = pa.array(done, pa.bool_())
    return pa.table(columns)


def task_of(episode: int) -> int:
    """Episodes 0, 2, 3, ... do the first task, episode 1 the second."""
    return 1 if episode == 1 else 0


class _Video:
    """One mp4 stream the fixture appends episodes' frames to."""

    def __init__(self, path: Path, fps: int, height: int, width: int, codec: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        options = {"g": "2", "crf": "30", "preset": "12"} if codec == "libsvtav1" else {"g": "2", "crf": "18"}
        self.stream = self.container.add_stream(codec, rate=Fraction(fps), options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.frames = 0

    def add(self, frames: list[np.ndarray]) -> None:
        for image in frames:
            for packet in self.stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                self.container.mux(packet)
            self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def write_v2(root: Path, lengths: list[int], cameras: dict[str, tuple[int, int]] | None = None, fps: int = 50,
             version: str = "v2.1", chunks_size: int = 1000, motors: bool = False, next_done: bool = False,
             plain_lists: bool = False, codec: str = "libsvtav1") -> Path:
    """A v2.0 / v2.1 dataset: one parquet and one mp4 per camera per episode (v2.0: `video_info`)."""
    cameras = cameras or {"observation.images.cam_high": (48, 64), "observation.images.cam_left_wrist": (32, 32),
                          "observation.images.cam_right_wrist": (32, 32)}
    video_key = "video_info" if version == "v2.0" else "info"
    first = 0
    for e, length in enumerate(lengths):
        chunk = e // chunks_size
        path = root / f"data/chunk-{chunk:03d}/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_rows([(e, length, first)], plain_lists, next_done, fps), path)
        for c, (key, (h, w)) in enumerate(cameras.items()):
            video = _Video(root / f"videos/chunk-{chunk:03d}/{key}/episode_{e:06d}.mp4", fps, h, w, codec)
            video.add([frame_of(e, t, c, h, w) for t in range(length)])
            video.close()
        first += length
    (root / "meta").mkdir(parents=True, exist_ok=True)
    _jsonl(root / "meta/episodes.jsonl", [{"episode_index": e, "tasks": [TASKS[task_of(e)]], "length": n}
                                          for e, n in enumerate(lengths)])
    _jsonl(root / "meta/tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(TASKS)])
    info = {
        "codebase_version": version, "robot_type": "aloha", "total_episodes": len(lengths),
        "total_frames": sum(lengths), "total_tasks": len(TASKS), "total_videos": len(lengths) * len(cameras),
        "total_chunks": (len(lengths) - 1) // chunks_size + 1, "chunks_size": chunks_size, "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(cameras, fps, motors, video_key, next_done, codec),
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


def write_v3(root: Path, lengths: list[int], cameras: dict[str, tuple[int, int]] | None = None, fps: int = 50,
             episodes_per_file: int = 100, chunks_size: int = 1000, task_index_name: str | None = "task",
             motors: bool = False, next_done: bool = False, plain_lists: bool = False,
             codec: str = "libsvtav1", robot: Robot = ALOHA, version: str = "v3.0") -> Path:
    """A v3.0 dataset: `episodes_per_file` episodes share each data parquet and each camera's mp4,
    `chunks_size` files per chunk folder; tasks.parquet indexed by `task` (or an unnamed index)."""
    cameras = cameras or {"observation.images.cam_high": (48, 64), "observation.images.cam_left_wrist": (32, 32),
                          "observation.images.cam_right_wrist": (32, 32)}
    episode_rows: list[dict[str, Any]] = []
    first = 0
    groups = [list(range(i, min(i + episodes_per_file, len(lengths)))) for i in range(0, len(lengths), episodes_per_file)]
    for number, group in enumerate(groups):
        chunk, file = divmod(number, chunks_size)
        path = root / f"data/chunk-{chunk:03d}/file-{file:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        starts = np.cumsum([0] + [lengths[e] for e in group])[:-1] + first
        pq.write_table(_rows([(e, lengths[e], int(s)) for e, s in zip(group, starts)], plain_lists, next_done, fps,
                             robot), path, row_group_size=max(lengths))
        videos = {key: _Video(root / f"videos/{key}/chunk-{chunk:03d}/file-{file:03d}.mp4", fps, h, w, codec)
                  for key, (h, w) in cameras.items()}
        for e, start in zip(group, starts):
            row = {"episode_index": e, "tasks": [TASKS[task_of(e)]], "length": lengths[e],
                   "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": int(start), "dataset_to_index": int(start) + lengths[e]}
            for c, (key, (h, w)) in enumerate(cameras.items()):
                begin = videos[key].frames / fps
                videos[key].add([frame_of(e, t, c, h, w) for t in range(lengths[e])])
                row |= {f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                        f"videos/{key}/from_timestamp": begin, f"videos/{key}/to_timestamp": videos[key].frames / fps}
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    "stats/action/mean": action_of(e, 0, robot.dim).tolist()}
            episode_rows.append(row)
        for video in videos.values():
            video.close()
        first += sum(lengths[e] for e in group)
    meta = root / "meta/episodes/chunk-000"
    meta.mkdir(parents=True, exist_ok=True)
    half = max(len(episode_rows) // 2, 1)  # two episode-metadata files, as a long recording has
    for i, rows in enumerate([episode_rows[:half], episode_rows[half:]]):
        if rows:
            pq.write_table(pa.Table.from_pylist(rows), meta / f"file-{i:03d}.parquet")
    _write_tasks(root / "meta/tasks.parquet", task_index_name)
    info = {
        "codebase_version": version, "robot_type": robot.robot_type, "total_episodes": len(lengths),
        "total_frames": sum(lengths), "total_tasks": len(TASKS), "chunks_size": chunks_size,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(cameras, fps, motors, "info", next_done, codec, robot),
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


def _write_tasks(path: Path, index_name: str | None) -> None:
    """tasks.parquet as pandas writes it: the task text is the index (named `task`, or unnamed)."""
    column = index_name or "__index_level_0__"
    table = pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()), column: pa.array(TASKS)})
    pandas_meta = {"index_columns": [column], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": index_name, "field_name": column, "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ], "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), path)


def _jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))
