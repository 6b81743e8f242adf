"""The progress reranker's stage: its progress model trained on the target demonstrations (`reranker=progress`,
trained by target=all before the video stages, whose evaluation ranks with it, or alone by target=progress)."""

from __future__ import annotations

from pathlib import Path

from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.progress import ProgressModel, ProgressModule
from vidar.stages import FrameStage, StageResult, run_stage
from vidar.training.settings import TrainSettings


class ProgressTraining(FrameStage):
    """The progress stage of a run whose reranker is `progress` (settings: `reranker.train`)."""

    name = "progress"

    def build_model(self) -> ProgressModel:
        return ProgressModel(self.settings.width)

    def build_module(self, model: ProgressModel) -> ProgressModule:
        s = self.settings
        return ProgressModule(model, lr=s.lr, warmup_steps=s.warmup_steps, weight_decay=s.weight_decay)


def train_progress(run: TrainSettings, run_dir: Path, spec: EmbodimentSpec) -> StageResult:
    """Train (or skip, or resume) the progress model into RUN/progress/weights.safetensors."""
    if run.progress is None:
        raise ConfigError("the progress stage trains the progress reranker's model; choose reranker=progress")
    return run_stage(ProgressTraining(run, run.progress, spec), run_dir / ProgressTraining.name)
