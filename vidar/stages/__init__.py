"""Run training stages in order; each starts from the previous stage's weights and resumes by itself.

A stage folder holds `checkpoints/last.ckpt` while it runs and `weights.safetensors` when it is done.
Running the same command again in the same run folder skips finished stages and resumes the
unfinished one from its last checkpoint, at the same global step. `build_trainer` makes a stage's
Lightning Trainer (its logger, callbacks and strategy); the files themselves are `vidar.checkpoints`'.
A stage (`Stage`: the video stages of `vidar.stages.video`, the IDM's of `vidar.stages.idm`, and the stages
of small models learning from single frames, `FrameStage`: progress, autoencoder, bc) builds its own module,
data and trainer from the run's typed settings (`vidar.training.settings`).
"""

from __future__ import annotations

import json
import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass
from datetime import timedelta
from functools import cached_property
from pathlib import Path
from typing import Any, Protocol, Sequence

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from vidar.atomic import write_json
from vidar.checkpoints import IDENTITY_KEY, LAST, WEIGHTS, check_checkpoint, load_weights, save_weights
from vidar.errors import ConfigError
from vidar.nodes import plain
from vidar.training.distributed import build_strategy, sharded
from vidar.training.schedules import fit_timer
from vidar.training.settings import callback_nodes

log = logging.getLogger(__name__)

STAGE_SUMMARY = "stage.json"  # beside a finished stage's weights: its max_steps, the step it ended at, its metrics


@dataclass
class StageResult:
    """What one stage left behind."""

    name: str
    folder: Path
    weights: Path
    resumed_from_step: int | None
    global_step: int
    skipped: bool

    def as_dict(self) -> dict[str, Any]:
        """For train_summary.json (paths as strings)."""
        return self.__dict__ | {"folder": str(self.folder), "weights": str(self.weights)}


class Stage(Protocol):
    """One training stage: what it trains, on what data, with which trainer."""

    name: str

    @property
    def identity(self) -> dict[str, str]:
        """What model its weights belong to (`runs.identity` of its plugin node)."""

    @property
    def module(self) -> L.LightningModule:
        """The LightningModule it trains (built once)."""

    @property
    def datamodule(self) -> L.LightningDataModule:
        """Its data (built once)."""

    @property
    def max_steps(self) -> int:
        """The optimizer steps it trains for (`stage_steps` of its own setting)."""

    max_minutes: float | None
    """Its wall-clock budget, which its trainer stops at (`build_trainer`); None for none."""

    def trainer(self, folder: Path) -> L.Trainer:
        """A Lightning Trainer writing under `folder`."""


class StampIdentity(L.Callback):
    """Writes what model a Lightning checkpoint belongs to (`identity`) into it, for `check_checkpoint`."""

    def __init__(self, identity: dict[str, str]) -> None:
        self.identity = identity

    def on_save_checkpoint(self, trainer: L.Trainer, module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[IDENTITY_KEY] = self.identity


def full_state_dict(trainer: L.Trainer) -> dict[str, torch.Tensor] | None:
    """The gathered state dict under a sharding strategy (a collective: every rank calls it), else None.

    FSDP: the full state dict on rank 0, whatever `state_dict_type` the checkpoints use. ZeRO-3: every
    parameter gathered with DeepSpeed's `GatheredParameters` (verified on paper only: DeepSpeed is not
    installed where the tests run).
    """
    from lightning.pytorch.strategies import FSDPStrategy

    if isinstance(trainer.strategy, FSDPStrategy):  # full weights even when checkpoints are sharded
        from torch.distributed.fsdp import FullStateDictConfig, FullyShardedDataParallel, StateDictType

        config = FullStateDictConfig(offload_to_cpu=True, rank0_only=True)
        with FullyShardedDataParallel.state_dict_type(trainer.model, StateDictType.FULL_STATE_DICT, config):
            return trainer.model.state_dict()
    if sharded(trainer):
        import deepspeed

        module = trainer.lightning_module
        with deepspeed.zero.GatheredParameters(list(module.parameters()), modifier_rank=None):
            return {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
    return None


def build_logger(runner: DictConfig, save_dir: Path):
    """The configured Lightning logger (csv by default), writing under `save_dir`."""
    if runner.get("logger") is None:
        return False
    try:
        return instantiate(runner.logger, save_dir=str(save_dir))
    except Exception as exc:  # a missing optional dependency keeps its install hint
        raise ConfigError(f"cannot create logger {runner.logger.get('_target_')}: {exc}") from exc


def build_callbacks(runner: DictConfig, checkpoint_dir: Path, ema_decay: float | None = None) -> list[L.Callback]:
    """The configured callbacks; the checkpoint callback writes into `checkpoint_dir` and keeps one `last.ckpt`,
    overwritten at every save: the stage resumes from that file, and Lightning's version counter would write
    `last-v1.ckpt` beside a last.ckpt it did not write itself (a moved run), leaving the older one to resume.
    With `ema_decay`, Lightning's EMAWeightAveraging comes first, so that at the end of training it has copied
    the averaged weights into the module before the other callbacks (the closing evaluation) see it."""
    callbacks: list[L.Callback] = []
    if ema_decay:
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=float(ema_decay)))
    for name, node in callback_nodes(runner).items():
        extra = {"dirpath": str(checkpoint_dir), "enable_version_counter": False} if name == "checkpoint" else {}
        callbacks.append(instantiate(node, **extra))
    return callbacks


def stage_steps(runner: DictConfig, max_steps: int) -> int:
    """The steps a stage trains for: `trainer.max_steps` when set (0 or more, for every stage), else its own."""
    configured = int(runner.trainer.get("max_steps", -1))
    return configured if configured >= 0 else int(max_steps)


def build_trainer(
    runner: DictConfig, stage_dir: Path, max_steps: int, ema_decay: float | None = None, model: Any = None,
    max_minutes: float | None = None,
) -> L.Trainer:
    """A Lightning Trainer for one stage: logs, checkpoints and samples under `stage_dir`.

    `runner` holds the Lightning nodes `trainer`, `callbacks` and `logger` (`TrainSettings.runner`, or a
    composed config). A `trainer.strategy` node (trainer=ddp|fsdp|deepspeed) is built by `vidar.training.distributed`;
    `model` is what FSDP wraps block by block (the backbone or the IDM). `max_minutes` is the stage's wall-clock
    budget, Lightning's `max_time`: its Timer stops training at whichever of it and `max_steps` comes first, and
    its elapsed time travels in the checkpoint, so a resumed stage counts the minutes already trained.
    """
    node = plain(runner.trainer)
    overrides: dict[str, Any] = {"default_root_dir": str(stage_dir), "max_steps": stage_steps(runner, max_steps)}
    if max_minutes is not None:
        if node.get("max_time") is not None:
            raise ConfigError(f"trainer.max_time={node['max_time']!r} and a stage's max_minutes={max_minutes} both "
                              "set a time budget; keep one (trainer.max_time=null, or the stage's max_minutes=null)")
        overrides["max_time"] = timedelta(minutes=max_minutes)
    callbacks = build_callbacks(runner, stage_dir / "checkpoints", ema_decay)
    if isinstance(node.get("strategy"), dict):
        wait_s = sum(float(getattr(callback, "wait_budget_s", 0.0)) for callback in callbacks)
        overrides["strategy"] = build_strategy(node.pop("strategy"), model, extra_wait_s=wait_s)
    if node.get("enable_progress_bar", True):
        from vidar.callbacks.progress import StepProgressBar  # here: vidar.callbacks loads the simulator

        callbacks.append(StepProgressBar())
    return instantiate(node, logger=build_logger(runner, stage_dir), callbacks=callbacks, **overrides)


class FrameStage(ABC):
    """A stage that trains a small model from scratch on the target's single frames (the progress model, the
    frame autoencoder). `settings` holds batch_size, stride, augment and max_steps; a subclass names the stage
    and builds its model (which has an `identity`) and the LightningModule around it."""

    name: str
    max_minutes = None  # no time budget: a frame model trains for its steps

    def __init__(self, run: Any, settings: Any, spec: Any) -> None:
        self.run, self.settings, self.spec = run, settings, spec

    @abstractmethod
    def build_model(self) -> torch.nn.Module:
        """The model, freshly initialised."""

    @abstractmethod
    def build_module(self, model: torch.nn.Module) -> L.LightningModule:
        """The LightningModule that trains `model`."""

    def frame_options(self) -> dict[str, Any]:
        """More FrameDataModule arguments (e.g. `action_chunk`); none by default."""
        return {}

    @property
    def identity(self) -> dict[str, str]:
        return self.model.identity

    @cached_property
    def model(self) -> torch.nn.Module:
        return self.build_model()

    @cached_property
    def module(self) -> L.LightningModule:
        return self.build_module(self.model)

    @cached_property
    def datamodule(self) -> L.LightningDataModule:
        from vidar.data.datamodule import FrameDataModule
        from vidar.data.sources import target_source

        run, s = self.run, self.settings
        return FrameDataModule(
            [target_source(run.data)], height=run.clips.height, width=run.clips.width, batch_size=s.batch_size,
            num_workers=run.clips.num_workers, val_episodes=run.clips.val_episodes, stride=s.stride, seed=run.seed,
            embodiment=self.spec, augment=s.augment, episode_cache_mb=run.clips.episode_cache_mb,
            **self.frame_options(),
        )

    @property
    def max_steps(self) -> int:
        return stage_steps(self.run.runner, self.settings.max_steps)

    def trainer(self, folder: Path) -> L.Trainer:
        return build_trainer(self.run.runner, folder, self.settings.max_steps, model=self.model)


def time_budget(trainer: L.Trainer, max_minutes: float | None) -> dict[str, Any]:
    """For stage.json, where the stage has its own wall-clock budget (`max_minutes`; a `trainer.max_time` set by
    hand is not recorded): the budget, the minutes it trained (a resumed stage's include those its checkpoint
    held) and whether the budget, not `max_steps`, ended it."""
    timer = fit_timer(trainer)
    if max_minutes is None or timer is None:
        return {}
    return {"max_minutes": float(max_minutes), "train_minutes": round(timer.time_elapsed() / 60, 3),
            "stopped_by_time": trainer.global_step < trainer.max_steps}


def validated_at_end(trainer: L.Trainer) -> bool:
    """Whether the periodic validation already ran at the stage's last step."""
    interval = trainer.val_check_interval
    return isinstance(interval, int) and trainer.global_step % interval == 0


def finished_budget(folder: Path) -> tuple[int | None, float | None]:
    """The max_steps and max_minutes a finished stage trained under (its stage.json); None where it does not say."""
    try:
        summary = json.loads((folder / STAGE_SUMMARY).read_text())
        steps = int(summary["max_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None, None
    minutes = summary.get("max_minutes")
    return steps, float(minutes) if isinstance(minutes, (int, float)) else None


def check_finished_steps(name: str, folder: Path, steps: int, minutes: float | None = None) -> None:
    """A ConfigError where a finished stage's weights were trained under another max_steps than `steps` (or
    another max_minutes than `minutes`): the rerun would skip the stage and go on with a model of another length
    than configured."""
    finished, finished_minutes = finished_budget(folder)
    if finished is not None and finished != steps:
        raise ConfigError(
            f"stage {name} finished under max_steps {finished} ({folder / WEIGHTS}), but its max_steps is now "
            f"{steps}: set the stage's max_steps back to {finished} to use these weights, or start a new run "
            f"folder (another hydra.run.dir); to train this stage on to step {steps} instead, move {WEIGHTS} out "
            f"of {folder} and rerun: it resumes from {LAST} (the stages after it in the run were trained from the old "
            "weights: move theirs out too to train them again)"
        )
    if finished is not None and not _same_minutes(finished_minutes, minutes):
        was, now = (f"{m:g}" if m is not None else "null" for m in (finished_minutes, minutes))
        raise ConfigError(
            f"stage {name} finished under max_minutes {was} ({folder / WEIGHTS}), but its max_minutes "
            f"is now {now}: set it back to {was} to use these weights, or start a new run folder "
            f"(another hydra.run.dir); to train this stage on instead, move {WEIGHTS} out of {folder} and rerun: it "
            f"resumes from {LAST}, counting the minutes that checkpoint holds"
        )


def _same_minutes(a: float | None, b: float | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and abs(a - b) < 1e-6)


def check_resume_step(name: str, folder: Path, steps: int, resume_step: int | None) -> None:
    """A ConfigError where the stage's checkpoint is past `steps`: the stage would end at once, longer than
    configured."""
    if resume_step is not None and resume_step > steps:
        raise ConfigError(
            f"stage {name}'s checkpoint {folder / LAST} is at step {resume_step}, past its max_steps {steps}: set "
            f"the stage's max_steps to {resume_step} or more, or start a new run folder (another hydra.run.dir)"
        )


def run_stage(stage: Stage, folder: Path, callbacks: Sequence[L.Callback] = ()) -> StageResult:
    """Train one stage in `folder` (skip when done, resume when interrupted) and leave its weights.

    The stage's max_steps must be the one its weights were trained under (`check_finished_steps`), and its
    checkpoint's step at most (`check_resume_step`). `callbacks` come before the configured ones (their end of
    training first: e.g. `beside.TakeThreads` waiting for the IDM the closing evaluation decodes with).
    """
    name, module, identity = stage.name, stage.module, stage.identity
    minutes = stage.max_minutes
    folder.mkdir(parents=True, exist_ok=True)
    weights = folder / WEIGHTS
    if weights.exists():
        check_finished_steps(name, folder, stage.max_steps, minutes)
        log.info("stage %s is finished (%s): loading its weights", name, weights)
        load_weights(module, weights, identity)
        return StageResult(name, folder, weights, None, -1, skipped=True)
    last = folder / LAST
    resume_step = check_checkpoint(last, identity, module=module) if last.exists() else None
    check_resume_step(name, folder, stage.max_steps, resume_step)
    if resume_step is not None:
        log.info("stage %s: resuming from %s at step %d", name, last, resume_step)
    else:
        log.info("stage %s: starting in %s", name, folder)
    trainer = stage.trainer(folder)
    trainer.callbacks[:0] = callbacks
    trainer.callbacks.append(StampIdentity(identity))
    datamodule = stage.datamodule
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if last.exists() else None)
    if trainer.interrupted:
        raise KeyboardInterrupt(f"stage {name} was interrupted; rerun the same command to resume from {last}")
    if trainer.limit_val_batches != 0 and not validated_at_end(trainer):  # the stage's final samples and loss
        if sharded(trainer):  # Lightning's FSDP does not unshard for a trainer.validate() after fit
            log.warning("stage %s: no final validation under %s; its last samples are from the last periodic "
                        "validation (choose trainer.val_check_interval dividing the stage's steps)", name,
                        type(trainer.strategy).__name__)
        else:
            trainer.validate(module, datamodule=datamodule, verbose=False)
    budget = time_budget(trainer, minutes)
    if budget.get("stopped_by_time"):
        log.info("stage %s: its time budget (max_minutes %g) ended it at step %d of max_steps %d", name,
                 budget["max_minutes"], trainer.global_step, trainer.max_steps)
    state = full_state_dict(trainer)  # FSDP: every rank takes part in gathering the full weights
    if trainer.is_global_zero:  # one writer under DDP; the other ranks wait until the weights exist
        save_weights(module, weights, identity, state)
        summary = {"stage": name, "global_step": trainer.global_step, "max_steps": trainer.max_steps,
                   "resumed_from_step": resume_step, **budget,
                   "metrics": {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}}
        write_json(folder / STAGE_SUMMARY, summary)
    trainer.strategy.barrier("vidar-stage-saved")
    return StageResult(name, folder, weights, resume_step, trainer.global_step, skipped=False)
