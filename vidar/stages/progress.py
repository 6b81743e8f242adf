"""The progress reranker's stage: its progress model trained on the target demonstrations (`reranker=progress`,
trained by target=all before the video stages, whose evaluation ranks with it, or alone by target=progress)."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import lightning as L

from vidar.data.datamodule import FrameDataModule
from vidar.data.sources import target_source
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.progress import ProgressModel, ProgressModule
from vidar.stages import StageResult, build_trainer, run_stage
from vidar.training.settings import TrainSettings


class ProgressTraining:
    """The progress stage of a run whose reranker is `progress`."""

    name = "progress"

    def __init__(self, run: TrainSettings, spec: EmbodimentSpec) -> None:
        if run.progress is None:
            raise ConfigError("the progress stage trains the progress reranker's model; choose reranker=progress")
        self.run, self.spec, self.settings = run, spec, run.progress

    @property
    def identity(self) -> dict[str, str]:
        return self.model.identity

    @cached_property
    def model(self) -> ProgressModel:
        return ProgressModel(self.settings.width)

    @cached_property
    def module(self) -> L.LightningModule:
        s = self.settings
        return ProgressModule(self.model, lr=s.lr, warmup_steps=s.warmup_steps, weight_decay=s.weight_decay)

    @cached_property
    def datamodule(self) -> FrameDataModule:
        run, s = self.run, self.settings
        return FrameDataModule(
            [target_source(run.data)], height=run.clips.height, width=run.clips.width, batch_size=s.batch_size,
            num_workers=run.clips.num_workers, val_episodes=run.clips.val_episodes, stride=s.stride, seed=run.seed,
            embodiment=self.spec, augment=s.augment, episode_cache_mb=run.clips.episode_cache_mb,
        )

    def trainer(self, folder: Path) -> L.Trainer:
        return build_trainer(self.run.runner, folder, self.settings.max_steps, model=self.model)


def train_progress(run: TrainSettings, run_dir: Path, spec: EmbodimentSpec) -> StageResult:
    """Train (or skip, or resume) the progress model into RUN/progress/weights.safetensors."""
    return run_stage(ProgressTraining(run, spec), run_dir / "progress")
