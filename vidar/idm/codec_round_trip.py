"""Training the IDM on frames as the video model's codec returns them: the round trip through a frozen autoencoder.

The policy's IDM reads imagined frames, and a latent video model's frames all come out of its frozen decoder.
An IDM trained on rendered frames only reads the decoder's output worse than the frames it trained on: on the
`experiment=cpu_policy` run, the round trip alone (31 dB PSNR) nearly doubles the held-out L1 of a 4,000-step
ResNet IDM (docs/results/policy.md, `bench/idm_decoding_gap.py`). `CodecRoundTrip` replaces a share of each
training batch's frames by `decode(encode(frame) + latent_noise * N(0, 1))` (normalised latents, so the noise
is in units of the latents' spread); the noise stands in for the video model's own errors, larger than the
codec's.

Without latent noise the round trip is a fixed function of the frame, so `precompute` can compute it once per
training frame before the first step (`RoundTripFrames`, one uint8 copy of the frames in memory) instead of
encoding and decoding half of every batch: on the `experiment=cpu_policy` run that costs about 16 s once for
its 1,760 frames, where the batch-wise round trip makes each IDM step 19-37% dearer (`bench/bench_idm_train.py
--round-trip`, docs/results/policy.md). Each training item then takes its frame's
round trip with probability `probability`, before the colour jitter and flip (the batch-wise round trip comes
after them).

Config (`idm.train.codec_round_trip`): `probability` (the share of frames; 0 turns it off), `latent_noise`,
`weights` (the autoencoder's weights file; null: the run's own `autoencoder/weights.safetensors`, which
`target=all` with `backbone=latent_dit` trains before the IDM) and `precompute` (true: once per frame, which
needs `latent_noise` 0; false: on every batch).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset

from vidar.backbones.frame_autoencoder import RUN_FOLDER, load_frame_autoencoder
from vidar.checkpoints import WEIGHTS
from vidar.data.augment import WrappedDataset
from vidar.errors import ConfigError
from vidar.video.io import to_uint8

log = logging.getLogger(__name__)

KEYS = ("probability", "latent_noise", "weights", "precompute")


class CodecRoundTrip:
    """Frames [B, 3, H, W] in [-1, 1] -> the same batch with a random `probability` share of the frames replaced
    by their round trip through `autoencoder` (a frozen `FrameAutoencoder`), `latent_noise` added to the latents.

    The autoencoder is held outside any module's parameters, so an IDM's checkpoint and weights never carry it;
    it follows the frames' device on first use. Randomness comes from torch's global generator.
    """

    def __init__(self, autoencoder: torch.nn.Module, probability: float, latent_noise: float = 0.0,
                 precompute: bool = False) -> None:
        if not 0 < float(probability) <= 1:
            raise ConfigError(f"idm.train.codec_round_trip.probability={probability} must be in (0, 1]; 0 turns the "
                              "round trip off (the class is then not built)")
        if not float(latent_noise) >= 0:
            raise ConfigError(f"idm.train.codec_round_trip.latent_noise={latent_noise} must be >= 0; e.g. 0.3")
        if precompute and float(latent_noise) > 0:
            raise ConfigError(f"idm.train.codec_round_trip.precompute=true stores one round trip per frame, so it cannot "
                              f"draw new latent noise ({latent_noise}) each time; set latent_noise=0 or precompute=false")
        self.autoencoder = autoencoder.eval()
        self.probability, self.latent_noise = float(probability), float(latent_noise)
        self.precompute = bool(precompute)
        """True: `precomputed` wraps the training dataset; False: the IDM module calls this on every batch."""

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
                   float(config.get("latent_noise") or 0), bool(config.get("precompute") or False))

    @torch.no_grad()
    def decoded(self, frames: Tensor) -> Tensor:
        """Every frame's round trip, `decode(encode(frames) + latent_noise * N(0, 1))`, clamped to [-1, 1]."""
        self.autoencoder.to(frames.device)
        latents = self.autoencoder.encode(frames.float())
        if self.latent_noise > 0:
            latents = latents + self.latent_noise * torch.randn_like(latents)
        return self.autoencoder.decode(latents).clamp(-1, 1).to(frames.dtype)

    def precomputed(self, dataset: Dataset, batch_size: int = 64) -> RoundTripFrames:
        """`dataset` (items with a `frame`) wrapped so that each item takes its frame's stored round trip with
        probability `probability`; the round trips are computed once, by the wrapper's `prepare()`."""
        return RoundTripFrames(dataset, self, batch_size)

    @torch.no_grad()
    def __call__(self, frames: Tensor) -> Tensor:
        chosen = torch.rand(frames.shape[0]) < self.probability
        if not bool(chosen.any()):
            return frames
        chosen = chosen.to(frames.device)
        out = frames.clone()
        out[chosen] = self.decoded(frames[chosen])
        return out


class RoundTripFrames(WrappedDataset):
    """A frame dataset whose items take, with probability `round_trip.probability`, their frame's round trip
    through `round_trip`'s autoencoder, computed for every item once by `prepare()` and kept as uint8 (3 * H * W
    bytes a frame; the rendered frames are uint8 too). FrameDataModule prepares it when the training loader is
    built, in the main process, so neither a loader worker nor a run that only scores the splits computes it.
    Randomness comes from torch's global generator (each loader worker's own)."""

    def __init__(self, dataset: Dataset, round_trip: CodecRoundTrip, batch_size: int = 64) -> None:
        super().__init__(dataset)
        self.round_trip, self.batch_size = round_trip, int(batch_size)
        self.probability = round_trip.probability
        self.frames: Tensor | None = None

    def prepare(self) -> None:
        """Compute and store every item's round trip (once; later calls return at once)."""
        if self.frames is not None:
            return
        dataset, size, start, parts = self.dataset, self.batch_size, time.perf_counter(), []
        for first in range(0, len(dataset), size):
            frames = torch.stack([dataset[i]["frame"] for i in range(first, min(first + size, len(dataset)))])
            parts.append(to_uint8(self.round_trip.decoded(frames)))
        self.frames = torch.cat(parts) if parts else torch.empty(0, dtype=torch.uint8)
        log.info("codec round trip: %d training frames precomputed in %.1f s (%.1f MB)", len(self.frames),
                 time.perf_counter() - start, self.frames.numel() / 1e6)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self.frames is None:
            raise RuntimeError("RoundTripFrames: prepare() computes the round trips and must run before an item is "
                               "read (FrameDataModule.train_dataloader() runs it; vidar.data.augment.prepare_dataset "
                               "does it for a stack of wrappers)")
        item = self.dataset[index]
        return with_stored_frame(item, self.frames[index]) if torch.rand(()) < self.probability else item


def with_stored_frame(item: dict[str, Any], stored: Tensor) -> dict[str, Any]:
    """`item` with its frame replaced by a stored uint8 frame [3, H, W], in [-1, 1] and the item's dtype."""
    return dict(item, frame=(stored.float() / 127.5 - 1).to(item["frame"].dtype))


def enabled(config: Mapping[str, Any] | None) -> bool:
    """Whether `idm.train.codec_round_trip` turns the round trip on (a probability above 0)."""
    return bool(config) and float(config.get("probability") or 0) > 0


def reads_run_codec(config: Mapping[str, Any] | None) -> bool:
    """Whether the round trip is on and reads the run's own autoencoder (no `weights` file named)."""
    return enabled(config) and not config.get("weights")


def codec_weights(config: Mapping[str, Any], run_dir: Path) -> Path:
    """The autoencoder weights file the round trip reads: `weights`, else the run's own."""
    given = config.get("weights")
    return Path(str(given)).expanduser() if given else Path(run_dir) / RUN_FOLDER / WEIGHTS


def require_codec(config: Mapping[str, Any] | None, run_dir: Path, trained_first: bool = False) -> None:
    """Raise ConfigError when the round trip is on but its autoencoder does not exist and will not be trained
    before the IDM (`trained_first`: this run's autoencoder stage runs first and writes the run's own)."""
    if not enabled(config) or (trained_first and reads_run_codec(config)):
        return
    weights = codec_weights(config, run_dir)
    if not weights.is_file():
        raise ConfigError(
            f"idm.train.codec_round_trip needs a frame autoencoder, and {weights} does not exist: train the run with "
            "backbone=latent_dit and target=all or target=idm (its autoencoder stage runs before the IDM), or set "
            "idm.train.codec_round_trip.weights to a run's autoencoder/weights.safetensors, or set "
            "idm.train.codec_round_trip.probability=0 (the embedded default, conf/experiment/quickstart.yaml, turns it "
            "on; '~experiment' starts from the base config without it)")
