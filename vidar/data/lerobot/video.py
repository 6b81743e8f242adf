"""Frames of a LeRobot camera video by timestamp (PyAV), and writing such videos.

`VideoReader` decodes only what a request needs: it seeks to the keyframe before a frame when that is
ahead of where decoding stands (LeRobot encodes a keyframe every 2 frames), and otherwise decodes on,
so consecutive requests (a clip, a conversion) never decode a frame twice. Readers are kept open per
process in a small LRU (`open_reader`); a forked DataLoader worker opens its own.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from vidar.errors import DataError

log = logging.getLogger(__name__)

MAX_OPEN = 8
"""Videos each process keeps open (an open AV1 decoder holds a few MB)."""


def _av() -> Any:
    """PyAV, with a clear error when it is not installed."""
    try:
        import av
    except ImportError:
        raise DataError("reading or writing LeRobot videos needs PyAV: pip install 'av>=14,<19'") from None
    return av


class VideoReader:
    """One video file's frames at given timestamps (seconds), uint8 [N, H, W, 3]."""

    def __init__(self, path: Path, threads: int = 0) -> None:
        av = _av()
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"video {self.path} does not exist; download the dataset's videos again")
        try:
            self.container = av.open(str(self.path))
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as e:
            raise DataError(f"{self.path}: not a readable video ({e}); it is corrupt or truncated, "
                            "download it again") from e
        self.stream.thread_type = "AUTO" if threads != 1 else "SLICE"
        self.stream.codec_context.thread_count = threads
        self.threads = threads
        # our own converter to RGB: PyAV's shared one keeps a scaler whose threads a forked worker lacks
        self.reformatter = av.video.reformatter.VideoReformatter()
        rate = self.stream.average_rate or self.stream.base_rate or 30
        self.frame_s = 1.0 / float(rate)
        self.gop_s = 0.0  # the longest keyframe distance seen: seeking closer than that gains nothing
        self._frames: Any = None  # the running decode generator
        self._last: tuple[float, Any] | None = None  # the last decoded (time, frame)

    def close(self) -> None:
        """Release the file and the decoder."""
        self._frames = None
        self.container.close()

    def _time(self, frame: Any) -> float:
        return float(frame.pts * self.stream.time_base)

    def _seek(self, t: float) -> None:
        """Restart decoding at the keyframe at or before time `t` (a hair after it: float timestamps)."""
        target = max(int((t + 0.01 * self.frame_s) / self.stream.time_base), 0)
        self.container.seek(target, backward=True, any_frame=False, stream=self.stream)
        self._frames = self.container.decode(self.stream)
        self._last = None

    def _next(self) -> tuple[float, Any] | None:
        """The next decoded (time, frame), or None at the end of the video."""
        for frame in self._frames:
            if frame.pts is not None:
                self._last = (self._time(frame), frame)
                return self._last
        return None

    def frames(self, timestamps: np.ndarray, tolerance_s: float | None = None) -> np.ndarray:
        """The frame nearest each timestamp (sorted ascending), within `tolerance_s` (default half a frame)."""
        av = _av()
        ts = np.asarray(timestamps, dtype=np.float64)
        if ts.size == 0:
            raise DataError(f"{self.path}: no timestamps requested")
        if np.any(np.diff(ts) < 0):
            raise DataError(f"{self.path}: timestamps must be sorted ascending")
        tol = 0.5 * self.frame_s if tolerance_s is None else tolerance_s
        out: list[np.ndarray] = []
        try:
            for t in ts:
                out.append(self._frame_at(float(t), tol))
        except av.error.FFmpegError as e:
            raise DataError(f"{self.path}: decoding failed ({e}); the video is corrupt, download it again") from e
        return np.stack(out)

    def _frame_at(self, t: float, tol: float) -> np.ndarray:
        """Decode up to the frame nearest `t` and return it as RGB."""
        last = self._last
        if self._frames is None or last is None or t < last[0] - tol or t - last[0] > max(self.gop_s, 2 * self.frame_s):
            self._seek(t)
            landed = self._next()
            if landed is None:
                raise self._short(t)
            self.gop_s = max(self.gop_s, t - landed[0])
        current = self._last
        while current[0] < t - tol:
            step = self._next()
            if step is None:
                raise self._short(t, current[0])
            current = step
        if abs(current[0] - t) > tol:
            raise DataError(f"{self.path}: no frame within {tol * 1e3:.1f} ms of {t:.4f} s (nearest at "
                            f"{current[0]:.4f} s); its timestamps do not follow the dataset's fps, re-encode it")
        return self.reformatter.reformat(current[1], format="rgb24", threads=self.threads).to_ndarray()

    def _short(self, t: float, last: float | None = None) -> DataError:
        held = "no frames" if last is None else f"frames up to {last:.3f} s"
        return DataError(f"{self.path}: the video holds {held} but a frame at {t:.3f} s is needed; the video is "
                         "shorter than its episode (an interrupted recording or download), re-encode or "
                         "re-download it, or drop the episode")


_readers: dict[int, OrderedDict[str, VideoReader]] = {}
"""Open readers by process: a forked worker must never close (or even drop) its parent's, whose decoder
threads do not exist in the child (freeing one there waits for them forever)."""


def open_reader(path: Path) -> VideoReader:
    """This process's open reader of `path` (least recently used closed beyond MAX_OPEN).

    Inside a DataLoader worker each decoder uses one thread (the workers already fill the cores).
    """
    readers = _readers.setdefault(os.getpid(), OrderedDict())
    reader = readers.get(str(path))
    if reader is not None:
        readers.move_to_end(str(path))
        return reader
    from torch.utils.data import get_worker_info

    reader = VideoReader(path, threads=1 if get_worker_info() is not None else 0)
    readers[str(path)] = reader
    while len(readers) > MAX_OPEN:
        readers.popitem(last=False)[1].close()
    return reader


class VideoWriter:
    """Frames appended to an mp4 at a constant rate (LeRobot's defaults: AV1 via libsvtav1, yuv420p, GOP 2)."""

    def __init__(self, path: Path, fps: float, height: int, width: int, codec: str = "libsvtav1",
                 crf: int | None = 30, gop: int = 2, pix_fmt: str = "yuv420p", preset: int | None = None) -> None:
        av = _av()
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        if height % 2 or width % 2:
            raise DataError(f"{path}: {height}x{width} frames cannot be stored as {pix_fmt} (it needs even sizes)")
        try:
            av.codec.Codec(codec, "w")
        except Exception:
            raise DataError(f"video codec {codec!r} has no encoder in this PyAV build; use libsvtav1 or libx264") from None
        options = {"g": str(gop)}
        if crf is not None:
            options["crf"] = str(crf)
        if codec == "libsvtav1":
            options["preset"] = str(12 if preset is None else preset)
        elif preset is not None:
            options["preset"] = str(preset)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.path), "w")
        self.rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream(codec, rate=self.rate, options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, pix_fmt
        self.frames = 0
        self.bytes = 0  # encoded so far (the file on disk lags behind the muxer's buffer)

    def write(self, frames: np.ndarray) -> None:
        """Append uint8 [N, H, W, 3] RGB frames."""
        av = _av()
        for frame in frames:
            self._mux(self.stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
            self.frames += 1

    def _mux(self, packets: list[Any]) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.container.mux(packet)

    def close(self) -> None:
        """Flush the encoder and finish the file."""
        self._mux(self.stream.encode())
        self.container.close()

    def info(self) -> dict[str, Any]:
        """The feature `info` entries LeRobot records for a video."""
        return {
            "video.height": self.stream.height, "video.width": self.stream.width,
            "video.codec": self.stream.codec_context.codec.canonical_name,
            "video.pix_fmt": self.stream.pix_fmt, "video.is_depth_map": False,
            "video.fps": _number(self.rate),
            "video.channels": 3, "has_audio": False,
        }


def _number(rate: Fraction) -> int | float:
    """A frame rate as JSON writes it: 50, or 29.97."""
    return int(rate) if rate.denominator == 1 else float(rate)
