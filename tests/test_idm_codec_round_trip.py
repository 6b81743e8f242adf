"""The IDM trained on frames round-tripped through a frozen frame autoencoder (idm.train.codec_round_trip)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

from vidar.backbones.frame_autoencoder import FrameAutoencoder, FrameAutoencoderModule
from vidar.checkpoints import save_weights
from vidar.commands.train import train
from vidar.data.datamodule import FrameDataModule
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.idm.codec_round_trip import CodecRoundTrip
from vidar.idm.module import IDMModule
from vidar.idm.resnet import ResNetIDM


def _codec(seed: int = 0) -> FrameAutoencoder:
    torch.manual_seed(seed)
    return FrameAutoencoder(width=4, latent_channels=2).eval()


def _save_codec(path: Path) -> Path:
    codec = _codec()
    save_weights(FrameAutoencoderModule(codec, 1.0, 0, 0.0), path, codec.identity)
    return path


def test_the_round_trip_replaces_the_chosen_share_of_frames_by_their_decoding():
    codec = _codec()
    frames = torch.rand(64, 3, 16, 16) * 2 - 1
    with torch.no_grad():
        decoded = codec.decode(codec.encode(frames)).clamp(-1, 1)
    torch.testing.assert_close(CodecRoundTrip(codec, 1.0)(frames), decoded)

    torch.manual_seed(5)
    chosen = torch.rand(64) < 0.25
    torch.manual_seed(5)
    out = CodecRoundTrip(codec, 0.25)(frames)
    assert 4 < int(chosen.sum()) < 32
    torch.testing.assert_close(out[chosen], decoded[chosen])
    assert torch.equal(out[~chosen], frames[~chosen])  # the others pass untouched

    torch.manual_seed(0)
    noisy = CodecRoundTrip(codec, 1.0, latent_noise=0.5)(frames)
    torch.manual_seed(0)
    noisier = CodecRoundTrip(codec, 1.0, latent_noise=2.0)(frames)
    assert 0 < (noisy - decoded).abs().mean() < (noisier - decoded).abs().mean()
    assert noisier.min() >= -1 and noisier.max() <= 1


def test_the_round_trip_is_configured_or_refused_with_the_fix(tmp_path):
    assert CodecRoundTrip.from_config(None, tmp_path) is None
    assert CodecRoundTrip.from_config({"probability": 0.0, "latent_noise": 0.0, "weights": None}, tmp_path) is None
    with pytest.raises(ConfigError, match=r"unknown keys \['noise'\]"):
        CodecRoundTrip.from_config({"probability": 0.5, "noise": 0.1}, tmp_path)
    with pytest.raises(ConfigError, match=r"autoencoder/weights.safetensors does not exist.*target=all backbone=latent_dit"):
        CodecRoundTrip.from_config({"probability": 0.5, "latent_noise": 0.0, "weights": None}, tmp_path)
    with pytest.raises(ConfigError, match=r"probability=1.5 must be in \(0, 1\]"):
        CodecRoundTrip(_codec(), 1.5)
    with pytest.raises(ConfigError, match="latent_noise=-0.1 must be >= 0"):
        CodecRoundTrip(_codec(), 0.5, -0.1)

    _save_codec(tmp_path / "autoencoder" / "weights.safetensors")  # the run's own autoencoder, found by default
    own = CodecRoundTrip.from_config({"probability": 0.5, "latent_noise": 0.2, "weights": None}, tmp_path)
    assert own.probability == 0.5 and own.latent_noise == 0.2
    assert not any(p.requires_grad for p in own.autoencoder.parameters())
    given = CodecRoundTrip.from_config({"probability": 1.0, "weights": str(tmp_path / "autoencoder" / "weights.safetensors")},
                                       tmp_path / "elsewhere")
    torch.testing.assert_close(given.autoencoder.latent_std, own.autoencoder.latent_std)


class _Recording:
    """A train_frames transform that counts the batches it sees and blanks them."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return torch.zeros_like(frames)


def test_the_idm_module_transforms_training_batches_only_and_saves_no_codec(tmp_path):
    root = tmp_path / "demos"
    ensure_synthetic_dataset(root, episodes=3, num_steps=40, seed=3, height=32, width=32)
    L.seed_everything(0)
    recording = _Recording()
    module = IDMModule(ResNetIDM(depth=18), lr=2e-3, warmup_steps=1, train_frames=recording)
    trainer = L.Trainer(max_steps=3, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, default_root_dir=str(tmp_path),
                        limit_val_batches=1, num_sanity_val_steps=1, check_val_every_n_epoch=1)
    trainer.fit(module, datamodule=FrameDataModule([{"root": str(root)}], 48, 32, batch_size=8))
    assert recording.calls == 3  # one call per training step; the sanity and epoch validations see real frames
    assert "train_frames" not in module.hparams

    with_codec = IDMModule(ResNetIDM(depth=18), train_frames=CodecRoundTrip(_codec(), 1.0))
    assert set(with_codec.state_dict()) == set(IDMModule(ResNetIDM(depth=18)).state_dict())


def test_train_refuses_a_round_trip_without_an_autoencoder_before_collecting(compose_config, tmp_path):
    cfg = compose_config("target=idm", "idm.train.codec_round_trip.probability=0.5", f"data.root={tmp_path / 'demos'}")
    with pytest.raises(ConfigError, match=r"run/autoencoder/weights.safetensors does not exist"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "demos").exists()  # refused before any demonstration was made
