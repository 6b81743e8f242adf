"""The backbone interface: latent codec, text conditioner and velocity network, in vidar's time convention.

A backbone is registered under the entry-point group `vidar.backbones` and built with the keyword
arguments of its Hydra node `backbone.params`. The shared LightningModule
(`vidar.video.module.VideoDiffusionModule`) owns everything else: noise, time sampling, the loss,
first-frame conditioning, classifier-free guidance and sampling.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn


@dataclass
class TextCondition:
    """Encoded prompts: token embeddings [B, L, D], a boolean mask [B, L] (True = real token) and,
    for backbones that also take one vector per prompt (HunyuanVideo's CLIP projection), `pooled` [B, P]."""

    tokens: Tensor
    mask: Tensor
    pooled: Tensor | None = None

    def __len__(self) -> int:
        return self.tokens.shape[0]

    def repeat_interleave(self, repeats: int) -> TextCondition:
        """Each prompt `repeats` times in a row (for K candidates per prompt)."""
        pooled = None if self.pooled is None else self.pooled.repeat_interleave(repeats, 0)
        return TextCondition(self.tokens.repeat_interleave(repeats, 0), self.mask.repeat_interleave(repeats, 0), pooled)

    @staticmethod
    def cat(first: TextCondition, second: TextCondition) -> TextCondition:
        """Concatenate along the batch, padding the shorter token axis."""
        if (first.pooled is None) != (second.pooled is None):
            raise ValueError("cannot concatenate text conditions with and without a pooled vector")
        length = max(first.tokens.shape[1], second.tokens.shape[1])

        def pad(c: TextCondition) -> TextCondition:
            extra = length - c.tokens.shape[1]
            if extra == 0:
                return c
            return TextCondition(
                nn.functional.pad(c.tokens, (0, 0, 0, extra)), nn.functional.pad(c.mask, (0, extra), value=False),
                c.pooled,
            )

        a, b = pad(first), pad(second)
        pooled = None if a.pooled is None else torch.cat([a.pooled, b.pooled])
        return TextCondition(torch.cat([a.tokens, b.tokens]), torch.cat([a.mask, b.mask]), pooled)


class Backbone(nn.Module, ABC):
    """A video model G in vidar's convention (see `vidar.video.flow`).

    Shapes: videos are [B, T, 3, H, W] in [-1, 1]; latents are [B, C, T', h, w]; times are
    per latent frame, [B, T'], with t = 1 for clean conditioning frames.
    """

    #: latent frames that hold the (clean) first observation
    condition_latent_frames: int = 1
    #: True when encode / encode_text are frozen (never trained), so their outputs may be cached on disk
    #: (`video.encoding_cache`, vidar.video.cache)
    frozen_encoders: bool = False

    @classmethod
    def preflight(cls, **params: Any) -> None:
        """Check, without loading any weights, that `params` (the node `backbone.params`) can build this backbone:
        weights folders and their parts. A ConfigError otherwise; `train` calls it before its first stage, so a
        run that cannot reach its video stages stops in seconds. Nothing to check by default."""

    @abstractmethod
    def encode(self, video: Tensor) -> Tensor:
        """Pixels [B, T, 3, H, W] in [-1, 1] -> latents [B, C, T', h, w]."""

    @abstractmethod
    def decode(self, latents: Tensor) -> Tensor:
        """Latents [B, C, T', h, w] -> pixels [B, T, 3, H, W] in [-1, 1]."""

    @abstractmethod
    def encode_text(self, prompts: list[str]) -> TextCondition:
        """Prompts -> text conditioning; the empty prompt is the unconditional one."""

    @abstractmethod
    def velocity(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        """v(x_t, t, c) = predicted x_1 - x_0, shaped like x_t; t is [B, T'] in [0, 1]."""

    def latent_frames(self, num_frames: int) -> int:
        """Latent frames for a video of `num_frames` pixel frames (identity for pixel space)."""
        return num_frames

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters the optimizer updates; frozen codecs and text encoders stay out."""
        return (p for p in self.parameters() if p.requires_grad)
