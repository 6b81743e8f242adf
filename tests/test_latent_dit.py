"""The latent video model: a frame autoencoder trained as a stage, frozen, its latents cached, and the tiny DiT
trained in its latent space (backbone=latent_dit)."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from vidar.backbones.frame_autoencoder import (FrameAutoencoder, FrameAutoencoderModule, load_frame_autoencoder)
from vidar.backbones.latent_dit import LatentDiT
from vidar.checkpoints import save_weights
from vidar.commands.train import train
from vidar.errors import ConfigError
from vidar.runs import load_video
from vidar.stages.video import encoding_cache
from vidar.training.settings import TrainSettings


def test_the_autoencoder_stage_trains_then_the_dit_trains_on_its_cached_latents(compose_config, tmp_path):
    from conftest import LATENT, TINY_DATA

    overrides = [*LATENT, "target=video", "stage=[finetune]", "trainer.max_steps=-1", "stage.finetune.max_steps=4",
                 "backbone.autoencoder.max_steps=60", f"video.encoding_cache_dir={tmp_path / 'cache'}",
                 f"data.root={tmp_path / 'demos'}", "data.generate.num_steps=30"]
    overrides = [*TINY_DATA, *overrides]
    summary = train(compose_config(*overrides, tiny=False), tmp_path / "run")
    assert summary["autoencoder"]["global_step"] == 60 and summary["video"][0]["global_step"] == 4

    weights = tmp_path / "run" / "autoencoder" / "weights.safetensors"
    saved = OmegaConf.load(tmp_path / "run" / "config.yaml")
    assert saved.backbone.pretrained == str(weights.resolve())  # the run's config names its codec
    metrics = (tmp_path / "run" / "autoencoder" / "version_0" / "metrics.csv").read_text().splitlines()
    column = metrics[0].split(",").index("autoencoder/train_loss")
    losses = [float(row.split(",")[column]) for row in metrics[1:] if row.split(",")[column]]
    assert losses[-1] < 0.7 * losses[0]  # the autoencoder learns to reconstruct

    codec = load_frame_autoencoder(weights)
    assert codec.latent_std.ne(1).any() and not any(p.requires_grad for p in codec.parameters())
    module, cfg = load_video(tmp_path / "run", device="cpu")  # the video weights hold the frozen codec too
    assert isinstance(module.backbone, LatentDiT)
    torch.testing.assert_close(module.backbone.codec.latent_mean, codec.latent_mean)
    video = torch.rand(1, 4, 3, 48, 32) * 2 - 1
    latents = module.backbone.encode(video)
    assert latents.shape == (1, 4, 4, 12, 8) and module.backbone.decode(latents).shape == video.shape
    trainable = {n for n, p in module.backbone.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("dit.") and ".text_encoder." not in n for n in trainable)

    cache = encoding_cache(TrainSettings.from_config(cfg), module.backbone)  # the latents went through the cache
    stored = sorted((cache.root / "latents").glob("*.safetensors"))
    assert stored and cache.root.parent == tmp_path / "cache"
    again = train(compose_config(*overrides, tiny=False), tmp_path / "run")
    assert again["autoencoder"]["skipped"] and again["video"][0]["skipped"]


def test_the_latent_backbone_says_what_it_needs(tmp_path):
    with pytest.raises(ConfigError, match="needs its frame autoencoder"):
        LatentDiT()
    with pytest.raises(ConfigError, match="no frame autoencoder at"):
        LatentDiT(pretrained=str(tmp_path / "missing.safetensors"))
    with pytest.raises(ConfigError, match="is not a file"):
        LatentDiT.preflight(pretrained=str(tmp_path / "missing.safetensors"))
    save_weights(torch.nn.Linear(2, 2), tmp_path / "other.safetensors", {"name": "progress", "params": "{}"})
    with pytest.raises(ConfigError, match="holds weights of progress, not a frame autoencoder"):
        load_frame_autoencoder(tmp_path / "other.safetensors")
    codec = FrameAutoencoder(width=4, latent_channels=2)
    save_weights(FrameAutoencoderModule(codec, 1.0, 0, 0.0), tmp_path / "ae.safetensors", codec.identity)
    with pytest.raises(ConfigError, match="takes its channels from the autoencoder"):
        LatentDiT(pretrained=str(tmp_path / "ae.safetensors"), channels=3)
    with pytest.raises(ConfigError, match="do not divide by the autoencoder's compression 4"):
        codec.encode(torch.zeros(1, 3, 30, 32))
