"""Writing videos (mp4 through imageio-ffmpeg) and frame strips (PNG) atomically."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from torch import Tensor

from vidar.atomic import atomic_path


def to_uint8(pixels: Tensor) -> Tensor:
    """Pixels in [-1, 1] (any shape, clamped) -> uint8 0..255 of the same shape, on the same device."""
    return ((pixels.detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)


def to_uint8_frames(video: Tensor) -> np.ndarray:
    """[T, 3, H, W] in [-1, 1] -> uint8 [T, H, W, 3]."""
    return to_uint8(video).permute(0, 2, 3, 1).cpu().numpy()


def _atomic(path: Path, write) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return path


def write_mp4(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """uint8 [T, H, W, 3] -> H.264 mp4 (sizes padded to even numbers, as the codec needs)."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    return _atomic(
        Path(path), lambda p: iio.imwrite(p, frames, extension=".mp4", fps=fps, plugin="FFMPEG", macro_block_size=1)
    )


def write_strip(path: str | Path, frames: np.ndarray, max_frames: int = 8) -> Path:
    """A PNG of up to `max_frames` evenly spaced frames side by side."""
    index = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    strip = np.concatenate(list(frames[index]), axis=1)
    return _atomic(Path(path), lambda p: iio.imwrite(p, strip, extension=".png"))

