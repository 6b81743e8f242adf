"""Sampling as a pipeline (diffusers' split of model, scheduler and pipeline): backbone + sampler + CFG + K seeds.

Validation samples, `python -m vidar generate` and the Vidar policy all imagine videos through
`VideoPipeline`: the first observation is encoded once per prompt, every candidate gets its own seeded
noise, candidates are integrated together in batches of at most `max_batch` network rows (with
classifier-free guidance a candidate takes two), and the latents are decoded one candidate at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from vidar.backbones.base import Backbone, TextCondition
from vidar.errors import ConfigError
from vidar.video import flow

PRECISIONS = ("auto", "32", "bf16")
"""`auto`: bfloat16 autocast on a GPU, float32 on a CPU (where bf16 does not pay for small models)."""

TextEncoder = Callable[[Sequence[str]], TextCondition]


class StateTokens(Protocol):
    """What turns joint states into the condition's state token (vidar.video.state.StateEncoder)."""

    state_dim: int

    def append(self, text: TextCondition, state: Tensor) -> TextCondition: ...


class VideoPipeline:
    """Imagine K candidate futures per first observation in one call, in vidar's time convention.

    `encode_text` defaults to the backbone's own (the LightningModule passes its cached one). Candidate k
    of every prompt starts from the noise of seeds[k], so a candidate does not depend on K, on
    `max_batch` or on the other prompts in the batch. `eta` > 0 (Euler only) samples stochastically
    (`flow.stochastic_step`), each step's fresh noise seeded from seeds[k] too (`flow.step_seeds`). With
    `encode_state` (a model trained with `video.state_conditioning`) every call takes the joint state at each
    first frame, in both guidance branches.
    """

    def __init__(
        self,
        backbone: Backbone,
        steps: int = 20,
        guidance_scale: float = 5.0,
        shift: float = 5.0,
        sampler: str = "euler",
        max_batch: int | None = None,
        precision: str = "auto",
        encode_text: TextEncoder | None = None,
        encode_state: StateTokens | None = None,
        eta: float = 0.0,
    ) -> None:
        if precision not in PRECISIONS:
            raise ConfigError(f"sampling precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        if max_batch is not None and int(max_batch) < 1:
            raise ConfigError(f"max_batch must be a positive number of network rows or null, got {max_batch}")
        self.backbone = backbone
        self.steps, self.guidance_scale, self.shift = int(steps), float(guidance_scale), float(shift)
        self.integrate = flow.sampler(sampler, eta)
        self.sampler, self.eta = sampler, float(eta)
        self.max_batch = None if max_batch is None else int(max_batch)
        self.precision = precision
        self.encode_text = encode_text or (lambda prompts: backbone.encode_text(list(prompts)))
        self.encode_state = encode_state

    @property
    def uses_state(self) -> bool:
        """Whether the model conditions on the joint state (every call then needs `states`)."""
        return self.encode_state is not None

    @property
    def guided(self) -> bool:
        """Whether sampling runs the unconditional branch too (guidance scale other than 1)."""
        return self.guidance_scale != 1.0

    def candidates_per_batch(self, total: int) -> int:
        """How many candidates integrate together: max_batch network rows, two per candidate with CFG."""
        if self.max_batch is None:
            return total
        return max(1, self.max_batch // (2 if self.guided else 1))

    def autocast(self, device: torch.device) -> torch.autocast:
        """bfloat16 autocast where the precision asks for it (auto: on CUDA only)."""
        bf16 = self.precision == "bf16" or (self.precision == "auto" and device.type == "cuda")
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)

    @torch.no_grad()
    def __call__(self, first_frames: Tensor, prompts: Sequence[str], num_frames: int,
                 seeds: Sequence[int] | Sequence[Sequence[int]] = (0,), states: Tensor | None = None) -> Tensor:
        """Videos [B, K, num_frames, 3, H, W] in [-1, 1] from first frames [B, 3, H, W].

        `seeds`: K seeds shared by every first frame, or one list of K seeds per first frame. `states`: the joint
        state [B, state_dim] at each first frame, required by (and only by) a model that conditions on it.
        """
        if first_frames.dim() != 4 or first_frames.shape[1] != 3:
            raise ConfigError(f"first frames must be [B, 3, H, W], got {tuple(first_frames.shape)}")
        if len(prompts) != first_frames.shape[0]:
            raise ConfigError(f"{len(prompts)} prompts for {first_frames.shape[0]} first frames; give one each")
        b = first_frames.shape[0]
        rows = [list(s) for s in seeds] if len(seeds) and np.ndim(seeds[0]) > 0 else [list(seeds)] * b
        if len(rows) != b or not rows[0] or any(len(row) != len(rows[0]) for row in rows):
            raise ConfigError(f"sampling needs K >= 1 seeds, shared or one equal-length list per first frame "
                              f"({b}), got {seeds}")
        self._check_states(states, b)
        backbone, k = self.backbone, len(rows[0])
        device = first_frames.device
        with self.autocast(device):
            condition = backbone.encode(first_frames[:, None]).float()  # [B, C, T'?, h, w]
            n_cond = backbone.condition_latent_frames
            condition = condition[:, :, :n_cond].repeat_interleave(k, 0)
            shape = (condition.shape[1], backbone.latent_frames(num_frames), *condition.shape[3:])
            flat_seeds = [s for row in rows for s in row]
            noise = flow.seeded_noise(shape, flat_seeds, device=device, dtype=torch.float32)
            text = self.encode_text(list(prompts)).repeat_interleave(k)
            empty = self.encode_text([""]).repeat_interleave(b * k) if self.guided else None
            if states is not None:  # the state token in both branches: an observation, like the first frame
                rows_state = states.to(device).repeat_interleave(k, 0)
                text = self.encode_state.append(text, rows_state)
                empty = None if empty is None else self.encode_state.append(empty, rows_state)
            per_batch = self.candidates_per_batch(b * k)
            latents = torch.cat([
                self._integrate(noise[i:i + per_batch], condition[i:i + per_batch], _rows(text, i, per_batch),
                                None if empty is None else _rows(empty, i, per_batch), flat_seeds[i:i + per_batch])
                for i in range(0, b * k, per_batch)
            ])
            height, width = first_frames.shape[-2:]  # a backbone may pad clips to its VAE's grid
            video = torch.cat([backbone.decode(latents[i:i + 1]).float() for i in range(len(latents))])
        video = video.clamp(-1, 1)[:, :num_frames, :, :height, :width]
        return video.reshape(b, k, *video.shape[1:])

    @torch.no_grad()
    def reimagine(self, clips: Tensor, prompts: Sequence[str], strength: float, seeds: Sequence[int],
                  states: Tensor | None = None) -> Tensor:
        """Real clips [B, T, 3, H, W] in [-1, 1] re-imagined by the model: each clip's latents are noised to the
        time at which the sampler's last `strength` share of its steps begins (`round(strength * steps)` steps;
        diffusers' img2img convention), then denoised from there with the first frame kept, as in `__call__`.

        Strength 1 imagines from noise and the first frame alone (what the policy sees); a small strength keeps
        the clip's motion and gives it the model's own rendering. One seed per clip. Returns [B, T, 3, H, W].
        """
        if clips.dim() != 5 or clips.shape[2] != 3:
            raise ConfigError(f"clips must be [B, T, 3, H, W], got {tuple(clips.shape)}")
        b, num_frames = clips.shape[:2]
        if len(prompts) != b or len(seeds) != b:
            raise ConfigError(f"{len(prompts)} prompts and {len(seeds)} seeds for {b} clips; give one of each per clip")
        run = round(float(strength) * self.steps)
        if not 0 < float(strength) <= 1 or run < 1:
            raise ConfigError(f"strength={strength} must be in (0, 1] and leave at least one of the {self.steps} "
                              f"sampling steps to run (strength >= {0.5 / self.steps:.3g})")
        self._check_states(states, b)
        backbone, start_step = self.backbone, self.steps - run
        device = clips.device
        with self.autocast(device):
            latents = backbone.encode(clips).float()  # [B, C, T', h, w]
            condition = latents[:, :, :backbone.condition_latent_frames]
            noise = flow.seeded_noise(latents.shape[1:], list(seeds), device=device, dtype=torch.float32)
            t0 = torch.full((b,), flow.start_time(self.steps, self.shift, start_step), device=device)
            text = self.encode_text(list(prompts))
            empty = self.encode_text([""]).repeat_interleave(b) if self.guided else None
            if states is not None:
                text = self.encode_state.append(text, states.to(device))
                empty = None if empty is None else self.encode_state.append(empty, states.to(device))
            per_batch = self.candidates_per_batch(b)
            start = flow.interpolate(noise, latents, t0)
            out = torch.cat([
                self._integrate(start[i:i + per_batch], condition[i:i + per_batch], _rows(text, i, per_batch),
                                None if empty is None else _rows(empty, i, per_batch), list(seeds[i:i + per_batch]),
                                start_step)
                for i in range(0, b, per_batch)
            ])
            height, width = clips.shape[-2:]
            video = torch.cat([backbone.decode(out[i:i + 1]).float() for i in range(len(out))])
        return video.clamp(-1, 1)[:, :num_frames, :, :height, :width]

    def _integrate(self, noise: Tensor, condition: Tensor, text: TextCondition,
                   empty: TextCondition | None, seeds: Sequence[int], start_step: int = 0) -> Tensor:
        """Latents of one batch of candidates (one seed each): the sampler from noise (or, from `start_step`, a
        partly noised sample) to data with CFG and the first frame kept."""
        backbone, n_cond, scale = self.backbone, condition.shape[2], self.guidance_scale
        if empty is not None:
            text = TextCondition.cat(text, empty)

        def velocity(x: Tensor, t: Tensor) -> Tensor:
            times = flow.conditioned_times(t, x.shape[2], n_cond)
            if empty is None:
                return backbone.velocity(x, times, text).float()
            v = backbone.velocity(torch.cat([x, x]), torch.cat([times, times]), text).float()
            conditional, unconditional = v.chunk(2)
            return flow.classifier_free_guidance(conditional, unconditional, scale)

        def keep_condition(x: Tensor, t: Tensor) -> Tensor:
            x = x.clone()
            x[:, :, :n_cond] = condition
            return x

        stochastic = {}
        if self.eta > 0:
            stochastic = {"eta": self.eta, "step_noise": lambda step: flow.seeded_noise(
                noise.shape[1:], flow.step_seeds(seeds, step), device=noise.device, dtype=noise.dtype)}
        return self.integrate(velocity, noise, steps=self.steps, shift=self.shift, clamp=keep_condition,
                              start_step=start_step, **stochastic)

    def _check_states(self, states: Tensor | None, b: int) -> None:
        """States where the model needs them, one per first frame, and none where it takes none."""
        if self.encode_state is None:
            if states is not None:
                raise ConfigError("joint states were given to a video model trained without state conditioning "
                                  "(video.state_conditioning=false); leave them out")
            return
        if states is None:
            raise ConfigError("this video model conditions on the robot's joint state (video.state_conditioning); "
                              "pass the joint state at each first frame (states=[B, state_dim])")
        if states.dim() != 2 or states.shape != (b, self.encode_state.state_dim):
            raise ConfigError(f"states must be [B, state_dim] = [{b}, {self.encode_state.state_dim}], "
                              f"got {tuple(states.shape)}")


def _rows(text: TextCondition, start: int, count: int) -> TextCondition:
    """Rows start .. start+count of a text condition."""
    pooled = None if text.pooled is None else text.pooled[start:start + count]
    return TextCondition(text.tokens[start:start + count], text.mask[start:start + count], pooled)
