"""A small convolutional frame autoencoder: the frozen latent codec of `latent_dit`, as a VAE is Wan2.2's.

Each frame of a clip is encoded on its own (spatial compression `2 ** levels`, no temporal compression) into
`latent_channels` channels, normalised per channel by the latent statistics it keeps (tracked while it
trains), so the diffusion model sees latents of about unit scale. `train`'s autoencoder stage trains it on
the target's frames (L1 + MSE reconstruction); a weights file records its shape, so `load_frame_autoencoder`
rebuilds it from the file alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vidar.errors import ConfigError
from vidar.training.frame_models import FrameModelModule

NAME = "frame_autoencoder"
"""The model's name in its weights' identity."""
RUN_FOLDER = "autoencoder"
"""Its stage's folder in a run: RUN/autoencoder/weights.safetensors is a latent backbone's `pretrained`."""


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(1, c_out), nn.GELU(),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.GroupNorm(1, c_out), nn.GELU())


class FrameAutoencoder(nn.Module):
    """Frames [N, 3, H, W] in [-1, 1] <-> latents [N, latent_channels, H / 2**levels, W / 2**levels]."""

    def __init__(self, width: int = 32, latent_channels: int = 8, levels: int = 2, momentum: float = 0.01) -> None:
        super().__init__()
        if width < 1 or latent_channels < 1 or levels < 1:
            raise ConfigError(f"the frame autoencoder needs positive width, latent_channels and levels, got {width}, "
                              f"{latent_channels}, {levels}")
        self.width, self.latent_channels, self.levels = int(width), int(latent_channels), int(levels)
        self.momentum = float(momentum)
        down: list[nn.Module] = [nn.Conv2d(3, width, 3, padding=1)]
        channels = width
        for _ in range(levels):
            down += [_block(channels, 2 * channels), nn.AvgPool2d(2)]
            channels *= 2
        down.append(nn.Conv2d(channels, latent_channels, 1))
        self.encoder = nn.Sequential(*down)
        up: list[nn.Module] = [nn.Conv2d(latent_channels, channels, 3, padding=1)]
        for _ in range(levels):
            up += [nn.Upsample(scale_factor=2, mode="nearest"), _block(channels, channels // 2)]
            channels //= 2
        up.append(nn.Conv2d(channels, 3, 3, padding=1))
        self.decoder = nn.Sequential(*up)
        self.register_buffer("latent_mean", torch.zeros(latent_channels))
        self.register_buffer("latent_std", torch.ones(latent_channels))

    @property
    def factor(self) -> int:
        """Spatial compression: frames of H x W give latents of H / factor x W / factor."""
        return 2 ** self.levels

    @property
    def identity(self) -> dict[str, str]:
        """What its weights belong to (`vidar.checkpoints`)."""
        return autoencoder_identity(self.width, self.latent_channels, self.levels)

    def check_size(self, height: int, width: int) -> None:
        if height % self.factor or width % self.factor:
            raise ConfigError(f"frames of {height}x{width} do not divide by the autoencoder's compression "
                              f"{self.factor}; choose data.height / data.width divisible by {self.factor}")

    def raw_latents(self, frames: Tensor) -> Tensor:
        self.check_size(*frames.shape[-2:])
        return self.encoder(frames)

    def encode(self, frames: Tensor) -> Tensor:
        """Normalised latents of frames."""
        shape = (1, -1, 1, 1)
        return (self.raw_latents(frames) - self.latent_mean.view(shape)) / self.latent_std.view(shape)

    def decode(self, latents: Tensor) -> Tensor:
        """Frames in [-1, 1] of normalised latents."""
        shape = (1, -1, 1, 1)
        return self.decoder(latents * self.latent_std.view(shape) + self.latent_mean.view(shape)).clamp(-1, 1)

    @torch.no_grad()
    def track(self, raw: Tensor) -> None:
        """Move the latent statistics towards those of a training batch's raw latents."""
        mean = raw.mean(dim=(0, 2, 3))
        std = raw.std(dim=(0, 2, 3)).clamp_min(1e-4)
        self.latent_mean.lerp_(mean, self.momentum)
        self.latent_std.lerp_(std, self.momentum)


def autoencoder_identity(width: int, latent_channels: int, levels: int) -> dict[str, str]:
    """The identity of a frame autoencoder's weights: its name and shape."""
    params = {"width": int(width), "latent_channels": int(latent_channels), "levels": int(levels)}
    return {"name": NAME, "params": json.dumps(params, sort_keys=True)}


class FrameAutoencoderModule(FrameModelModule):
    """Trains a FrameAutoencoder on batches with `frame` [B, 3, H, W] (FrameDataset's): L1 + MSE reconstruction
    of the raw latents' decoding, AdamW, linear warm-up; validation logs `autoencoder/val_psnr`."""

    what = "frame autoencoder"
    train_metric = "autoencoder/train_loss"

    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        """L1 + MSE reconstruction; the latent statistics follow the batch (training only)."""
        frames = batch["frame"]
        raw = self.model.raw_latents(frames)
        out = self.model.decoder(raw)
        if self.training:
            self.model.track(raw)
        return (out - frames).abs().mean() + F.mse_loss(out, frames)

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        frames = batch["frame"]
        decoded = self.model.decode(self.model.encode(frames))
        mse = ((decoded - frames) / 2).pow(2).mean(dim=(1, 2, 3)).clamp_min(1e-10)  # on [0, 1] pixels
        self.log("autoencoder/val_psnr", (-10 * torch.log10(mse)).mean(), add_dataloader_idx=False)



def load_frame_autoencoder(path: str | Path) -> FrameAutoencoder:
    """The frame autoencoder saved in `path` (an autoencoder stage's weights.safetensors), frozen, in eval mode."""
    model = FrameAutoencoderModule.load(
        path, NAME, FrameAutoencoder, "leave backbone.pretrained=null so `python -m vidar train "
        "backbone=latent_dit` trains one (its autoencoder stage), or give a run's autoencoder/weights.safetensors")
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model
