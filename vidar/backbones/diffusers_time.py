"""diffusers' flow-matching time convention, and its conversion to vidar's (`vidar.video.flow`).

vidar: t in [0, 1], t = 0 noise, t = 1 data, the network predicts v = data - noise. diffusers' flow-matching
models (Wan, HunyuanVideo) and schedulers: sigma = 1 - t, model timesteps sigma x 1000, prediction noise -
data = -v. Each adapter converts at its own boundary with these functions (and so may a plugin backbone);
the UniPC sampler of `vidar.video.flow` drives diffusers' scheduler through them.
"""

from __future__ import annotations

from torch import Tensor

DIFFUSERS_TIMESTEP_SCALE = 1000.0


def to_diffusers_sigma(t: Tensor) -> Tensor:
    """Our time t -> diffusers' noise level sigma = 1 - t."""
    return 1 - t


def from_diffusers_sigma(sigma: Tensor) -> Tensor:
    """diffusers' sigma -> our time t = 1 - sigma."""
    return 1 - sigma


def to_diffusers_timestep(t: Tensor) -> Tensor:
    """Our time t -> diffusers' model timestep (1 - t) * 1000."""
    return to_diffusers_sigma(t) * DIFFUSERS_TIMESTEP_SCALE


def from_diffusers_velocity(v: Tensor) -> Tensor:
    """diffusers' prediction (noise - data) -> our velocity (data - noise)."""
    return -v


def to_diffusers_velocity(v: Tensor) -> Tensor:
    """Our velocity (data - noise) -> diffusers' prediction (noise - data)."""
    return -v
