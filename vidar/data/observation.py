"""Vidar's unified observation space: all camera views in one frame, and the matching prompt."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from vidar.embodiment import VIEWS, EmbodimentSpec
from vidar.errors import DataError

Region = tuple[int, int, int, int]


def layout(spec: EmbodimentSpec, height: int, width: int) -> dict[str, Region]:
    """Region (top, bottom, left, right) of each camera in the unified frame's VIEWS slots: the first camera on
    the top 2/3, the next ones side by side below at half width. Slots a robot has no camera for stay black,
    so every embodiment's frame has the same layout."""
    cams = spec.camera_names
    below = VIEWS - 1
    if height % 3 or width % below:
        raise DataError(
            f"observation size {height}x{width} (height x width) does not fit embodiment {spec.name!r}: "
            f"the height must be divisible by 3 and the width by {below}; set data.height / data.width "
            f"(full scale is 720 x 640)"
        )
    split, cell = 2 * height // 3, width // below
    regions = {cams[0]: (0, split, 0, width)}
    for i, name in enumerate(cams[1:]):
        regions[name] = (split, height, i * cell, (i + 1) * cell)
    return regions


def resize(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize uint8 frames [..., H, W, 3] with antialiased bilinear resampling."""
    if frames.shape[-3:-1] == (height, width):
        return frames
    lead = frames.shape[:-3]
    x = torch.from_numpy(np.ascontiguousarray(frames)).reshape(-1, *frames.shape[-3:])
    x = x.permute(0, 3, 1, 2).float()
    y = F.interpolate(x, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    y = y.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    return y.reshape(*lead, height, width, 3).numpy()


def aggregate(views: dict[str, np.ndarray], spec: EmbodimentSpec, height: int, width: int) -> np.ndarray:
    """Compose camera views (each uint8 [H,W,3] or [T,H,W,3]) into one uint8 [..., height, width, 3] frame."""
    if not views:
        raise DataError("aggregate() got no camera views; pass at least one of " + ", ".join(spec.camera_names))
    regions = layout(spec, height, width)
    named = {spec.camera(name).name: view for name, view in views.items()}
    lead = None
    for name, view in named.items():
        if view.dtype != np.uint8 or view.ndim not in (3, 4) or view.shape[-1] != 3:
            raise DataError(
                f"view `{name}` must be uint8 [H,W,3] or [T,H,W,3], got {view.dtype} {view.shape}"
            )
        if lead is not None and view.shape[:-3] != lead:
            raise DataError(
                f"view `{name}` has {view.shape[:-3]} frames but another view has {lead}; "
                "all views must hold the same time steps"
            )
        lead = view.shape[:-3]
    out = np.zeros((*lead, height, width, 3), dtype=np.uint8)
    for name, (y0, y1, x0, x1) in regions.items():
        if name in named:
            out[..., y0:y1, x0:x1, :] = resize(named[name], y1 - y0, x1 - x0)
    return out


def to_model_range(frames: np.ndarray) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float32 [..., 3, H, W] in [-1, 1]: how every model in vidar takes pixels."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).movedim(-1, -3)
    return x.float().div_(127.5).sub_(1.0)


def unified_frame(views: dict[str, np.ndarray], spec: EmbodimentSpec, height: int, width: int) -> torch.Tensor:
    """Camera images {view: uint8 [..., H, W, 3]} -> the unified frame as the video model takes it, float32
    [..., 3, height, width] in [-1, 1] (`aggregate`, then `to_model_range`)."""
    return to_model_range(aggregate(views, spec, height, width))


def build_prompt(spec: EmbodimentSpec, task: str, present: tuple[str, ...] | None = None) -> str:
    """The paper's prompt: style and the roles of the views that exist (`present`; all by default), then robot
    and task."""
    roles = [cam.role for cam in spec.cameras if present is None or cam.name in present] or [spec.cameras[0].role]
    if len(roles) == 1:
        views = f"one view: {roles[0]}"
    else:
        listed = ", ".join(roles[:-1]) + ("," if len(roles) > 2 else "") + f" and {roles[-1]}"
        views = f"{_count(len(roles))} views: {listed}"
    return (
        f"The whole scene is in a realistic, industrial art style with {views}. "
        f"The {spec.robot} robot is currently performing the following task: {task}"
    )


def _count(n: int) -> str:
    """Small numbers as words, as in the paper's text."""
    words = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
    return words[n] if n < len(words) else str(n)
