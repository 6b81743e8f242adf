"""`latent_dit`: the tiny DiT in the latent space of a frozen frame autoencoder, the shape of wan22 and hunyuan
(frozen VAE + trained transformer) at CPU scale.

`pretrained` is the frame autoencoder's weights file (`vidar.backbones.frame_autoencoder`); a run with
`backbone.pretrained: null` trains one first, as its autoencoder stage (RUN/autoencoder/weights.safetensors),
and fills the path in (a run moved elsewhere points at it again with `pretrained=`, as for wan22). The codec and the hashed-word text encoder are frozen (`frozen_encoders`), so
`video.encoding_cache: auto` keeps every clip's latents and every prompt's embedding on disk, keyed by the
autoencoder file among the rest. The transformer (`TinyDiT` over `latent_channels` channels, small patches)
is what trains.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import Tensor

from vidar.backbones.base import Backbone, TextCondition
from vidar.backbones.frame_autoencoder import load_frame_autoencoder
from vidar.backbones.tiny_dit import TinyDiT
from vidar.errors import ConfigError


class LatentDiT(Backbone):
    """A frozen FrameAutoencoder (from `pretrained`) around a TinyDiT; the other params are TinyDiT's."""

    frozen_encoders = True
    _no_split_modules = ["DiTBlock"]

    def __init__(self, pretrained: str | None = None, **dit: Any) -> None:
        super().__init__()
        if pretrained is None:
            raise ConfigError("backbone=latent_dit needs its frame autoencoder: backbone.pretrained=FILE (a "
                              "run's autoencoder/weights.safetensors), or `python -m vidar train` with it null, "
                              "which trains one first")
        self.codec = load_frame_autoencoder(pretrained)
        if "channels" in dit:
            raise ConfigError("backbone=latent_dit takes its channels from the autoencoder; drop backbone.params."
                              "channels")
        self.dit = TinyDiT(channels=self.codec.latent_channels, **dit)
        for parameter in self.dit.text_encoder.parameters():  # frozen, so prompts' embeddings may be cached
            parameter.requires_grad_(False)

    @classmethod
    def preflight(cls, pretrained: str | None = None, **dit: Any) -> None:
        """A given autoencoder file must exist (null: the run trains one)."""
        if pretrained is not None and not Path(str(pretrained)).expanduser().is_file():
            raise ConfigError(f"backbone.pretrained={pretrained} is not a file; give a run's "
                              "autoencoder/weights.safetensors, or leave it null to train one in this run")

    def train(self, mode: bool = True) -> LatentDiT:
        super().train(mode)
        self.codec.eval()  # frozen: its statistics and layers never switch to training
        return self

    def encode(self, video: Tensor) -> Tensor:
        b, t = video.shape[:2]
        latents = self.codec.encode(video.flatten(0, 1))
        return latents.view(b, t, *latents.shape[1:]).transpose(1, 2).contiguous()

    def decode(self, latents: Tensor) -> Tensor:
        b, _, t = latents.shape[:3]
        frames = self.codec.decode(latents.transpose(1, 2).flatten(0, 1))
        return frames.view(b, t, *frames.shape[1:])

    def encode_text(self, prompts: list[str]) -> TextCondition:
        return self.dit.encode_text(prompts)

    def velocity(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        return self.dit.velocity(x_t, t, text)
