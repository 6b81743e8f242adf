"""Frames -> IDM -> actions at the right times: one home for the replay and the vidar policies.

Every frame of a clip sits at a known time (`vidar.data.clips.clip_frame_times`, the grid training clips
are sampled on); the IDM reads one action per frame, and the actions are interpolated linearly to the
simulator's control rate for any ratio of the two rates, integer or not.
"""

from __future__ import annotations

import numpy as np
import torch

from vidar.data.observation import to_model_range
from vidar.errors import ConfigError
from vidar.protocol import CONTROL_HZ  # the default rate to interpolate to; policies pass their embodiment's


def to_control_rate(actions: np.ndarray, times: np.ndarray, rate: float = CONTROL_HZ) -> np.ndarray:
    """Actions [T, A] at `times` (seconds, increasing, from 0) -> one per control step [floor(times[-1] rate) + 1, A].

    Step n runs at n / rate seconds; its action is interpolated linearly between the frames around it.
    """
    actions = np.asarray(actions, dtype=np.float32)
    times = np.asarray(times, dtype=np.float64)
    if actions.ndim != 2 or len(actions) != len(times):
        raise ConfigError(f"need one time per action: actions {actions.shape}, times {times.shape}")
    if len(actions) == 1:
        return actions.copy()
    if np.any(np.diff(times) <= 0):
        raise ConfigError(f"frame times must increase, got {times.tolist()}")
    steps = np.arange(int(np.floor((times[-1] - times[0]) * rate + 1e-6)) + 1) / rate + times[0]
    columns = [np.interp(steps, times, actions[:, j]) for j in range(actions.shape[1])]
    return np.stack(columns, axis=1).astype(np.float32)


def smoothing_window(window: int) -> int:
    """`policy.smooth_frames`, checked: an odd positive number of frames (1: no smoothing)."""
    if int(window) < 1 or int(window) % 2 == 0:
        raise ConfigError(f"policy.smooth_frames must be an odd positive number of frames (1: no smoothing), got {window}")
    return int(window)


def smooth_over_frames(actions: np.ndarray, window: int) -> np.ndarray:
    """Each frame's action [T, A] -> the mean of the `window` frames' actions centred on it (odd; 1: unchanged).

    The IDM reads every frame on its own, so its errors on imagined frames differ from frame to frame; the
    mean over neighbouring frames averages them out, at the cost of rounding sharp turns of the motion. At
    the clip's ends the window shrinks to the frames there are (the first frame: itself and the next
    `window // 2`), so a motion at constant speed is unchanged but at the two ends, which move inwards.
    """
    window = smoothing_window(window)
    actions = np.asarray(actions, dtype=np.float32)
    if window == 1 or len(actions) < 2:
        return actions.copy()
    half = window // 2
    sums = np.concatenate([np.zeros((1, actions.shape[1]), np.float64), np.cumsum(actions, axis=0, dtype=np.float64)])
    start = np.clip(np.arange(len(actions)) - half, 0, len(actions))
    stop = np.clip(np.arange(len(actions)) + half + 1, 0, len(actions))
    return ((sums[stop] - sums[start]) / (stop - start)[:, None]).astype(np.float32)


def steps_of(frames: int, fps: float, rate: float = CONTROL_HZ) -> int:
    """Control steps spanned by `frames` frame intervals at `fps` (e.g. 8 frames at 10 fps: 40 steps)."""
    return int(round(frames * rate / fps))


def module_device(module: torch.nn.Module) -> torch.device:
    """Where a module's parameters are (cpu for a module without any)."""
    parameter = next(module.parameters(), None)
    return parameter.device if parameter is not None else torch.device("cpu")


class FrameDecoder:
    """Aggregated frames (uint8 [T, H, W, 3] or float [T, 3, H, W] in [-1, 1]) -> real-unit actions [T, A]."""

    def __init__(self, model: torch.nn.Module, batch_size: int = 64, precision: str = "32") -> None:
        from vidar.idm.base import PRECISIONS

        if precision not in PRECISIONS:
            raise ConfigError(f"IDM precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.model, self.batch_size, self.precision = model, int(batch_size), precision

    @property
    def device(self) -> torch.device:
        return module_device(self.model)

    @torch.no_grad()
    def __call__(self, frames: np.ndarray | torch.Tensor) -> torch.Tensor:
        """float32 actions [T, A] on the CPU."""
        if isinstance(frames, np.ndarray):
            x = to_model_range(frames)
        else:
            x = frames.float()
        out = [self.model.predict(x[i:i + self.batch_size].to(self.device), self.precision).cpu()
               for i in range(0, len(x), self.batch_size)]
        return torch.cat(out).float()
