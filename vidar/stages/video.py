"""The video model's stages (`stage=[pretrain,finetune]`): each builds its module, data and trainer from the
run's typed settings, and starts from the weights the previous stage left in the shared backbone."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Sequence

import lightning as L
import numpy as np
import torch

from vidar import builders
from vidar.backbones.base import Backbone
from vidar.checkpoints import load_weights
from vidar.data.datamodule import VideoDataModule
from vidar.data.sources import prepare_source, target_source
from vidar.errors import ConfigError
from vidar.runs import identity, video_module
from vidar.stages import StageResult, build_trainer, run_stage, stage_steps
from vidar.training.distributed import shards_parameters
from vidar.training.settings import TrainSettings, VideoStage
from vidar.video.cache import EncodingCache, backbone_key
from vidar.video.state import NO_CLIP_STATES, StateEncoder, state_statistics, text_token_dim


def stage_sources(run: TrainSettings, stage: VideoStage) -> list[dict[str, Any]]:
    """The data sources a stage trains on: the target demonstrations, or the pre-training mixture."""
    if stage.data == "target":
        return [target_source(run.data)]
    mixture = run.data.get("mixture") or []
    if not mixture:
        raise ConfigError(
            f"stage {stage.name} trains on data.mixture, which is empty; list datasets in data.mixture "
            "or leave the stage out: stage=[finetune]"
        )
    return [prepare_source(s, run.data) for s in mixture]


def video_datamodule(sources: list[dict[str, Any]], run: TrainSettings) -> VideoDataModule:
    """Clips of `sources`, cut and batched as `run.clips` says."""
    c = run.clips
    return VideoDataModule(
        sources, num_frames=c.num_frames, fps=c.fps, height=c.height, width=c.width, batch_size=c.batch_size,
        num_workers=c.num_workers, val_episodes=c.val_episodes, samples_per_episode=c.samples_per_episode,
        seed=run.seed, episode_cache_mb=c.episode_cache_mb,
    )


def encoding_cache(run: TrainSettings, backbone: Backbone) -> EncodingCache | None:
    """The disk cache of latents and text embeddings that `video.encoding_cache` asks for (auto: frozen encoders)."""
    setting = run.video.encoding_cache
    if setting is False or (setting == "auto" and not backbone.frozen_encoders):
        return None
    if not backbone.frozen_encoders:
        raise ConfigError(f"video.encoding_cache=true needs a backbone with frozen encoders; backbone="
                          f"{run.backbone.name} trains its encoder, so its latents change: set video.encoding_cache=false")
    node = builders.plain(run.backbone)
    return EncodingCache(Path(run.video.encoding_cache_dir).expanduser(), backbone_key(node), identity=node)


def state_encoder(run: TrainSettings, backbone: Backbone) -> StateEncoder | None:
    """G's joint-state token (`video.state_conditioning`), standardised by the target's training states; None
    without state conditioning."""
    if not run.video.state_conditioning:
        return None
    data = video_datamodule([target_source(run.data)], run)
    data.setup("fit")
    episodes = [e for d in data.train_sets for e in d.store.episodes]
    states = [e.read_signals(slice(None))[0] for e in episodes]
    if not states or any(q is None for q in states) or len({q.shape[1] for q in states}) > 1:
        raise ConfigError("video.state_conditioning=true needs the target's joint states (qpos) at one size in "
                          "every training episode, and its episodes store none (or several sizes); set "
                          "video.state_conditioning=false")
    merged = torch.from_numpy(np.concatenate(states))
    mean, std = state_statistics(merged)
    return StateEncoder(merged.shape[1], text_token_dim(backbone), mean, std)


class VideoTraining:
    """One video stage of a run, on `backbone` (shared by the stages, so each starts where the last ended) and,
    with state conditioning, on the shared `state` encoder."""

    def __init__(self, run: TrainSettings, stage: VideoStage, backbone: Backbone,
                 state: StateEncoder | None = None) -> None:
        self.run, self.stage, self.backbone, self.state = run, stage, backbone, state
        self.name = stage.name

    @property
    def identity(self) -> dict[str, str]:
        return identity(self.run.backbone)

    @cached_property
    def module(self) -> L.LightningModule:
        return video_module(self.run.video, self.stage.optim(self.run.backbone_optim), self.run.clips.fps,
                            self.backbone, encoding_cache(self.run, self.backbone), lr_decay=self.stage.lr_decay,
                            lr_cooldown=self.stage.lr_cooldown, state_encoder=self.state)

    @cached_property
    def datamodule(self) -> VideoDataModule:
        data = video_datamodule(stage_sources(self.run, self.stage), self.run)
        if self.state is not None:  # before the stage trains: a clip without qpos would fail at its first step
            data.setup("fit")
            if not all(d.signals for d in data.train_sets):
                raise ConfigError(NO_CLIP_STATES.format(clips=f"stage {self.name}'s clips"))
        return data

    @property
    def max_steps(self) -> int:
        return stage_steps(self.run.runner, self.stage.max_steps)

    @property
    def max_minutes(self) -> float | None:
        """The stage's wall-clock budget (`stage.<name>.max_minutes`), None for none."""
        return self.stage.max_minutes

    def trainer(self, folder: Path) -> L.Trainer:
        return build_trainer(self.run.runner, folder, self.stage.max_steps, self.run.video.ema_decay,
                             model=self.backbone, max_minutes=self.max_minutes)


def train_video(run: TrainSettings, run_dir: Path,
                callbacks: Callable[[VideoStage], Sequence[L.Callback]] | None = None) -> list[StageResult]:
    """Run the run's stages in order; each starts from the weights the previous one left in the module.
    `callbacks(stage)` are more callbacks for a stage's trainer, before the configured ones (`run_stage`)."""
    if not run.stages:
        raise ConfigError("no training stage configured; choose some with stage=[pretrain,finetune]")
    backbone = builders.build_backbone(run.backbone)
    state = state_encoder(run, backbone)
    fresh_each_stage = shards_parameters(run.runner.trainer.get("strategy"))
    results: list[StageResult] = []
    for stage in run.stages:
        if fresh_each_stage and results:  # FSDP / ZeRO-3 left the last stage's model sharded in place
            backbone = builders.build_backbone(run.backbone)
        training = VideoTraining(run, stage, backbone, state)
        if fresh_each_stage and results:
            load_weights(training.module, results[-1].weights, training.identity)
        results.append(run_stage(training, run_dir / "video" / stage.name, callbacks(stage) if callbacks else ()))
    return results
