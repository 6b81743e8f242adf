"""Rectified flow: the one home of vidar's time convention.

Convention (the paper's): t in [0, 1], x_0 ~ N(0, I) is noise, x_1 is data,
x_t = t x_1 + (1 - t) x_0, and the network predicts v = x_1 - x_0. Sampling integrates
dx/dt = v(x_t, t) from t = 0 to t = 1. diffusers' flow-matching models use sigma = 1 - t,
timesteps sigma * 1000 and v_diffusers = noise - data = -v; adapters convert at their boundary
with the functions of `vidar.backbones.diffusers_time`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from vidar.backbones.diffusers_time import from_diffusers_sigma, to_diffusers_sigma, to_diffusers_velocity
from vidar.errors import ConfigError

Velocity = Callable[[Tensor, Tensor], Tensor]
"""v(x_t, t): x_t [B, ...] and t [B] (or per-frame [B, T]) -> velocity shaped like x_t."""

TimestepKind = Literal["uniform", "logit_normal"]


def _broadcast(t: Tensor, like: Tensor) -> Tensor:
    """Shape t ([B] or [B, T] for per-frame times on [B, C, T, H, W]) to broadcast against `like`."""
    if t.dim() == 1:
        return t.reshape(-1, *([1] * (like.dim() - 1)))
    if t.dim() == 2 and like.dim() == 5:
        return t[:, None, :, None, None]
    raise ValueError(f"times of shape {tuple(t.shape)} do not fit samples of shape {tuple(like.shape)}")


def conditioned_times(t: Tensor, latent_frames: int, condition_frames: int) -> Tensor:
    """Per-frame times [B, T']: t on generated frames, 1 (clean data) on the first `condition_frames`."""
    times = t[:, None].expand(-1, latent_frames).clone()
    times[:, :condition_frames] = 1.0
    return times


def interpolate(noise: Tensor, data: Tensor, t: Tensor) -> Tensor:
    """x_t = t x_1 + (1 - t) x_0."""
    t = _broadcast(t, data).to(data.dtype)
    return t * data + (1 - t) * noise


def target_velocity(noise: Tensor, data: Tensor) -> Tensor:
    """The regression target v = x_1 - x_0."""
    return data - noise


def flow_loss(predicted: Tensor, noise: Tensor, data: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean squared error to x_1 - x_0, optionally over the elements where `mask` is true."""
    error = (predicted.float() - target_velocity(noise, data).float()) ** 2
    if mask is None:
        return error.mean()
    mask = mask.to(error.dtype).expand_as(error)
    return (error * mask).sum() / mask.sum().clamp_min(1.0)


def shift_time(t: Tensor, shift: float) -> Tensor:
    """Apply the SD3/Wan timestep shift, defined on the noise level sigma = 1 - t.

    sigma' = shift sigma / (1 + (shift - 1) sigma); shift > 1 spends more time near noise.
    """
    if shift <= 0:
        raise ConfigError(f"flow shift must be positive, got {shift}")
    sigma = 1 - t
    shifted = shift * sigma / (1 + (shift - 1) * sigma)
    return 1 - shifted


def sample_timesteps(
    n: int,
    kind: TimestepKind = "logit_normal",
    shift: float = 1.0,
    mean: float = 0.0,
    std: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Training times t in (0, 1): uniform, or sigmoid(N(mean, std)) as in the authors' code; then shifted."""
    if kind == "uniform":
        t = torch.rand(n, generator=generator, device=device)
    elif kind == "logit_normal":
        t = torch.sigmoid(mean + std * torch.randn(n, generator=generator, device=device))
    else:
        raise ConfigError(f"unknown timestep sampler '{kind}'; choose 'uniform' or 'logit_normal'")
    return shift_time(t, shift)


def time_grid(steps: int, shift: float = 1.0, device: torch.device | str | None = None) -> Tensor:
    """Sampling times from 0 (noise) to 1 (data), `steps + 1` points, shifted like the training times."""
    if steps < 1:
        raise ConfigError(f"sampling needs at least one step, got steps={steps}")
    return shift_time(torch.linspace(0.0, 1.0, steps + 1, device=device), shift)


def seeded_noise(shape: Sequence[int], seeds: Sequence[int], device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32) -> Tensor:
    """One Gaussian sample of `shape` per seed, stacked on a new first axis (reproducible per seed)."""
    samples = []
    for seed in seeds:
        generator = torch.Generator(device="cpu").manual_seed(int(seed))
        samples.append(torch.randn(tuple(shape), generator=generator, dtype=dtype))
    return torch.stack(samples).to(device)


def step_seeds(seeds: Sequence[int], step: int) -> list[int]:
    """The seeds of a stochastic sampler's fresh noise at `step`, one per candidate seed: distinct from the
    candidates' starting noise and from every other step's, and independent of which candidates share a batch."""
    return [int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(step) + 1]).generate_state(1)[0]) for seed in seeds]


def euler_step(x: Tensor, velocity: Tensor, t: float | Tensor, t_next: float | Tensor) -> Tensor:
    """One explicit Euler step x + (t_next - t) v."""
    return x + (t_next - t) * velocity


def stochastic_step(x: Tensor, velocity: Tensor, t: Tensor, t_next: Tensor, eta: float, fresh: Tensor) -> Tensor:
    """One step of DDIM's stochastic family in this convention (t < t_next < 1).

    The sample's predicted data is x1 = x + (1 - t) v and its noise x0 = x - t v; the step lands on
    x_next = t_next x1 + sqrt((1 - t_next)^2 - sigma^2) x0 + sigma fresh, `fresh` new Gaussian noise shaped like x,
    with sigma = eta (1 - t_next) sqrt(1 - (t (1 - t_next) / (t_next (1 - t)))^2). eta = 0 is the Euler step
    (the ODE); eta = 1 is ancestral (DDPM) sampling: sigma is then the spread of x_next given x_t and the data, so
    the sampled distribution tends to the ODE's as the steps shrink, while a sample is no longer a function of its
    starting noise.
    """
    t, t_next = torch.as_tensor(t, dtype=x.dtype), torch.as_tensor(t_next, dtype=x.dtype)
    data, old_noise = x + (1 - t) * velocity, x - t * velocity
    kept = (t * (1 - t_next) / (t_next * (1 - t))).clamp(max=1.0)
    sigma = eta * (1 - t_next) * (1 - kept ** 2).sqrt()
    return t_next * data + ((1 - t_next) ** 2 - sigma ** 2).clamp_min(0).sqrt() * old_noise + sigma * fresh


def check_eta(eta: float) -> float:
    """A stochastic sampler's eta must lie in [0, 1] (0: the deterministic ODE sampler, 1: ancestral)."""
    if not 0.0 <= float(eta) <= 1.0:
        raise ConfigError(f"sampler eta={eta} must be in [0, 1]: 0 integrates the ODE, 1 samples ancestrally (DDPM)")
    return float(eta)


def euler_sample(
    velocity_fn: Velocity,
    noise: Tensor,
    steps: int = 20,
    shift: float = 1.0,
    clamp: Callable[[Tensor, Tensor], Tensor] | None = None,
    start_step: int = 0,
    eta: float = 0.0,
    step_noise: Callable[[int], Tensor] | None = None,
) -> Tensor:
    """Integrate dx/dt = v(x, t) from t = 0 (noise) to 1 (data) with Euler steps.

    `noise` holds every candidate in its batch axis (K seeds are one batched call).
    `clamp(x, t)` may overwrite conditioning parts of x after every step (e.g. the first frame).
    `start_step` > 0 skips the grid's first steps: `noise` is then x at time `time_grid(steps, shift)[start_step]`
    (a partly noised sample, `start_time`), and only the remaining `steps - start_step` steps run.
    `eta` > 0 samples stochastically instead (`stochastic_step`), drawing step i's fresh noise from `step_noise(i)`
    (shaped like `noise`); the last step lands on the predicted data whatever eta is.
    """
    check_start(steps, start_step)
    if check_eta(eta) > 0 and step_noise is None:
        raise ConfigError("stochastic sampling (eta > 0) needs step_noise, the fresh noise of each step")
    grid = time_grid(steps, shift, device=noise.device)
    x = noise
    if clamp is not None:
        x = clamp(x, grid[start_step].expand(x.shape[0]))
    for i in range(start_step, steps):
        t = grid[i].expand(x.shape[0])
        if eta > 0 and i < steps - 1:
            x = stochastic_step(x, velocity_fn(x, t), grid[i], grid[i + 1], eta, step_noise(i).to(x))
        else:
            x = euler_step(x, velocity_fn(x, t), grid[i], grid[i + 1])
        if clamp is not None:
            x = clamp(x, grid[i + 1].expand(x.shape[0]))
    return x


def unipc_sample(
    velocity_fn: Velocity,
    noise: Tensor,
    steps: int = 20,
    shift: float = 1.0,
    clamp: Callable[[Tensor, Tensor], Tensor] | None = None,
    order: int = 2,
    start_step: int = 0,
) -> Tensor:
    """Integrate from noise to data with diffusers' UniPCMultistepScheduler (the sampler of Wan and the authors).

    The scheduler runs in diffusers' convention on this module's time grid (`time_grid(steps, shift)`,
    given to it as sigma = 1 - t, so the shift is applied once): each of its steps asks our velocity at
    t = 1 - sigma and receives it as diffusers' flow prediction, noise - data. `start_step` as for `euler_sample`:
    the scheduler then runs on the grid's last `steps - start_step` steps only.
    """
    from diffusers import UniPCMultistepScheduler

    check_start(steps, start_step)
    grid = time_grid(steps, shift, device="cpu")[start_step:]
    scheduler = UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=1.0,
                                        solver_order=order, final_sigmas_type="zero")
    scheduler.set_timesteps(sigmas=to_diffusers_sigma(grid[:-1]).numpy(), device=noise.device)
    x = noise if clamp is None else clamp(noise, grid[0].expand(noise.shape[0]).to(noise.device))
    for i, timestep in enumerate(scheduler.timesteps):
        t = from_diffusers_sigma(scheduler.sigmas[i]).to(noise.device, torch.float32).expand(x.shape[0])
        prediction = to_diffusers_velocity(velocity_fn(x, t))
        x = scheduler.step(prediction.to(x.dtype), timestep, x).prev_sample
        if clamp is not None:
            t_next = from_diffusers_sigma(scheduler.sigmas[i + 1]).to(noise.device, torch.float32)
            x = clamp(x, t_next.expand(x.shape[0]))
    return x


def check_start(steps: int, start_step: int) -> None:
    """A sampler's `start_step` must leave at least one of its `steps` to run."""
    if not 0 <= int(start_step) < int(steps):
        raise ConfigError(f"start_step={start_step} must be in [0, steps={steps}): at least one sampling step runs")


def start_time(steps: int, shift: float, start_step: int) -> float:
    """The time a sample has when a sampler starts at `start_step` of its `steps` (0: pure noise)."""
    check_start(steps, start_step)
    return float(time_grid(steps, shift)[start_step])


SAMPLERS: dict[str, Callable[..., Tensor]] = {"euler": euler_sample, "unipc": unipc_sample}
"""Sampler name (config `video.sampler`) -> integrator with euler_sample's signature (but eta and step_noise)."""

STOCHASTIC = ("euler",)
"""The samplers that take eta > 0."""


def sampler(name: str, eta: float = 0.0) -> Callable[..., Tensor]:
    """The integrator called `name`; an unknown name lists the choices, and eta > 0 needs a stochastic one."""
    if name not in SAMPLERS:
        raise ConfigError(f"unknown sampler '{name}'; choose one of: {', '.join(SAMPLERS)}")
    if check_eta(eta) > 0 and name not in STOCHASTIC:
        raise ConfigError(f"sampler {name!r} is deterministic; eta={eta} needs one of: {', '.join(STOCHASTIC)} "
                          f"(e.g. policy.sampler=euler), or eta=0")
    return SAMPLERS[name]


def classifier_free_guidance(conditional: Tensor, unconditional: Tensor, scale: float) -> Tensor:
    """v_uncond + scale (v_cond - v_uncond); scale 1 is the conditional velocity."""
    return unconditional + scale * (conditional - unconditional)

