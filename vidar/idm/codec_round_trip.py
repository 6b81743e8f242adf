"""Training the IDM on frames as the video model's codec returns them: the round trip through a frozen autoencoder.

The policy's IDM reads imagined frames, and a latent video model's frames all come out of its frozen decoder.
An IDM trained on rendered frames only reads the decoder's output worse than the frames it trained on: on the
`experiment=cpu_policy` run, the round trip alone (31 dB PSNR) nearly doubles the held-out L1 of a 4,000-step
ResNet IDM (docs/results/policy.md, `bench/idm_decoding_gap.py`). `CodecRoundTrip` replaces a share of each
training batch's frames by `decode(encode(frame) + latent_noise * N(0, 1))` (normalised latents, so the noise
is in units of the latents' spread); the noise stands in for the video model's own errors, larger than the
codec's.

Config (`idm.train.codec_round_trip`): `probability` (the share of frames; 0 turns it off), `latent_noise` and
`weights` (the autoencoder's weights file; null: the run's own `autoencoder/weights.safetensors`, which
`target=all` with `backbone=latent_dit` trains before the IDM).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from vidar.backbones.frame_autoencoder import RUN_FOLDER, load_frame_autoencoder
from vidar.checkpoints import WEIGHTS
from vidar.errors import ConfigError

KEYS = ("probability", "latent_noise", "weights")


class CodecRoundTrip:
    """Frames [B, 3, H, W] in [-1, 1] -> the same batch with a random `probability` share of the frames replaced
    by their round trip through `autoencoder` (a frozen `FrameAutoencoder`), `latent_noise` added to the latents.

    The autoencoder is held outside any module's parameters, so an IDM's checkpoint and weights never carry it;
    it follows the frames' device on first use. Randomness comes from torch's global generator.
    """

    def __init__(self, autoencoder: torch.nn.Module, probability: float, latent_noise: float = 0.0) -> None:
        if not 0 < float(probability) <= 1:
            raise ConfigError(f"idm.train.codec_round_trip.probability={probability} must be in (0, 1]; 0 turns the "
                              "round trip off (the class is then not built)")
        if not float(latent_noise) >= 0:
            raise ConfigError(f"idm.train.codec_round_trip.latent_noise={latent_noise} must be >= 0; e.g. 0.3")
        self.autoencoder = autoencoder.eval()
        self.probability, self.latent_noise = float(probability), float(latent_noise)

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None, run_dir: Path) -> CodecRoundTrip | None:
        """The round trip `idm.train.codec_round_trip` asks for in run folder `run_dir`; None when it is off."""
        unknown = sorted(set(config or {}) - set(KEYS))
        if unknown:
            raise ConfigError(f"idm.train.codec_round_trip has unknown keys {unknown}; allowed: {', '.join(KEYS)}")
        if not enabled(config):
            return None
        require_codec(config, run_dir)
        return cls(load_frame_autoencoder(codec_weights(config, run_dir)), float(config["probability"]),
                   float(config.get("latent_noise") or 0))

    @torch.no_grad()
    def __call__(self, frames: Tensor) -> Tensor:
        chosen = torch.rand(frames.shape[0]) < self.probability
        if not bool(chosen.any()):
            return frames
        self.autoencoder.to(frames.device)
        chosen = chosen.to(frames.device)
        latents = self.autoencoder.encode(frames[chosen].float())
        if self.latent_noise > 0:
            latents = latents + self.latent_noise * torch.randn_like(latents)
        out = frames.clone()
        out[chosen] = self.autoencoder.decode(latents).clamp(-1, 1).to(frames.dtype)
        return out


def enabled(config: Mapping[str, Any] | None) -> bool:
    """Whether `idm.train.codec_round_trip` turns the round trip on (a probability above 0)."""
    return bool(config) and float(config.get("probability") or 0) > 0


def codec_weights(config: Mapping[str, Any], run_dir: Path) -> Path:
    """The autoencoder weights file the round trip reads: `weights`, else the run's own."""
    given = config.get("weights")
    return Path(str(given)).expanduser() if given else Path(run_dir) / RUN_FOLDER / WEIGHTS


def require_codec(config: Mapping[str, Any] | None, run_dir: Path, trained_first: bool = False) -> None:
    """Raise ConfigError when the round trip is on but its autoencoder does not exist and will not be trained
    before the IDM (`trained_first`: this run's autoencoder stage runs first and writes the run's own)."""
    if not enabled(config) or (trained_first and not config.get("weights")):
        return
    weights = codec_weights(config, run_dir)
    if not weights.is_file():
        raise ConfigError(
            f"idm.train.codec_round_trip needs a frame autoencoder, and {weights} does not exist: train the run with "
            "target=all backbone=latent_dit (its autoencoder stage runs before the IDM), or set "
            "idm.train.codec_round_trip.weights to a run's autoencoder/weights.safetensors, or set "
            "idm.train.codec_round_trip.probability=0")
