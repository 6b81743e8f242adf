"""The frame autoencoder's stage: a latent backbone's codec (`backbone=latent_dit` with `pretrained`
null) trained on the target's frames before the video stages, which then train in its latent space."""

from __future__ import annotations

from pathlib import Path

from vidar.backbones.frame_autoencoder import RUN_FOLDER, FrameAutoencoder, FrameAutoencoderModule
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.stages import FrameStage, StageResult, run_stage
from vidar.training.settings import AutoencoderTrainSettings, TrainSettings

class AutoencoderTraining(FrameStage):
    """The autoencoder stage of a run with a latent backbone (settings: `backbone.autoencoder`)."""

    name = RUN_FOLDER

    def build_model(self) -> FrameAutoencoder:
        s = self.settings
        model = FrameAutoencoder(width=s.width, latent_channels=s.latent_channels, levels=s.levels)
        model.check_size(self.run.clips.height, self.run.clips.width)
        return model

    def build_module(self, model: FrameAutoencoder) -> FrameAutoencoderModule:
        s = self.settings
        return FrameAutoencoderModule(model, lr=s.lr, warmup_steps=s.warmup_steps, weight_decay=s.weight_decay)


def train_autoencoder(run: TrainSettings, settings: AutoencoderTrainSettings | None, run_dir: Path,
                      spec: EmbodimentSpec) -> StageResult:
    """Train (or skip, or resume) the frame autoencoder into RUN/autoencoder/weights.safetensors."""
    if settings is None:
        raise ConfigError("the autoencoder stage trains a latent backbone's codec; choose backbone=latent_dit with "
                          "backbone.pretrained=null")
    return run_stage(AutoencoderTraining(run, settings, spec), run_dir / RUN_FOLDER)
