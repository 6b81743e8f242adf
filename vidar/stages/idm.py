"""The inverse dynamics model's stage: trained on the target demonstrations (and `idm.train.extra_data`), then
scored on every split (idm/metrics.json)."""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Sequence

import lightning as L
from lightning.pytorch.utilities import rank_zero_only

from vidar import builders
from vidar.checkpoints import load_weights
from vidar.data.datamodule import FrameDataModule
from vidar.data.sources import prepare_source, target_source
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.idm.codec_round_trip import CodecRoundTrip
from vidar.idm.reimagined import Reimagining, check_config, enabled
from vidar.runs import identity, load_video, read_config, video_stage_weights
from vidar.stages import StageResult, build_trainer, run_stage, stage_steps
from vidar.training.distributed import shards_parameters
from vidar.training.settings import TrainSettings


class IDMTraining:
    """The IDM stage of a run, for the target embodiment `spec`."""

    name = "idm"
    max_minutes = None  # no time budget: its cosine schedule is spread over its steps

    def __init__(self, run: TrainSettings, spec: EmbodimentSpec, run_dir: Path) -> None:
        self.run, self.spec, self.run_dir = run, spec, run_dir

    @property
    def identity(self) -> dict[str, str]:
        return identity(self.run.idm)

    @cached_property
    def model(self):
        return builders.build_idm(self.run.idm)

    @cached_property
    def round_trip(self) -> CodecRoundTrip | None:
        """`idm.train.codec_round_trip`: on every batch (the module's) or once per frame (the datamodule's)."""
        return CodecRoundTrip.from_config(self.run.idm_train.codec_round_trip, self.run_dir)

    @cached_property
    def reimagining(self) -> Reimagining | None:
        """`idm.train.reimagined`: a trained video model's rendering of the training clips, once per frame."""
        return load_reimagining(self.run.idm_train.reimagined)

    def train_wrapper(self):
        """What wraps each plain training dataset: the precomputed codec round trip, then the re-imagined frames
        on top (each a share of the items); None when neither is on."""
        round_trip, reimagining = self.round_trip, self.reimagining
        wrappers = [w for w in (round_trip.precomputed if round_trip is not None and round_trip.precompute else None,
                                reimagining.wrap if reimagining is not None else None) if w is not None]
        if not wrappers:
            return None

        def wrap(dataset):
            for wrapper in wrappers:
                dataset = wrapper(dataset)
            return dataset
        return wrap

    @cached_property
    def module(self) -> L.LightningModule:
        from vidar.idm.module import IDMModule

        optim, round_trip = self.run.idm_optim, self.round_trip
        return IDMModule(self.model, lr=optim.lr, warmup_steps=optim.warmup_steps, weight_decay=optim.weight_decay,
                         gripper_indices=self.spec.gripper_indices, tolerances=self.spec.tolerances.tolist(),
                         train_frames=round_trip if round_trip is not None and not round_trip.precompute else None)

    @cached_property
    def datamodule(self) -> FrameDataModule:
        run, train, d = self.run, self.run.idm_train, self.run.data
        extra = [prepare_source(source, d) for source in train.extra_data]
        return FrameDataModule(
            [target_source(d), *extra], height=run.clips.height, width=run.clips.width, batch_size=train.batch_size,
            num_workers=run.clips.num_workers, val_episodes=run.clips.val_episodes, stride=train.stride,
            seed=run.seed, embodiment=self.spec, augment=train.augment,
            eval_sources={name: prepare_source(source, d) for name, source in (d.get("idm_eval") or {}).items()},
            episode_cache_mb=run.clips.episode_cache_mb, val_train_episodes=train.val_train_episodes,
            train_wrapper=self.train_wrapper(),
        )

    @property
    def max_steps(self) -> int:
        return stage_steps(self.run.runner, self.run.idm_train.max_steps)

    def trainer(self, folder: Path) -> L.Trainer:
        return build_trainer(self.run.runner, folder, self.run.idm_train.max_steps, model=self.model)


def require_video_run(config) -> None:
    """Raise ConfigError when `idm.train.reimagined` is on but its `run` is no run folder with video weights."""
    check_config(config)
    if not enabled(config):
        return
    run = Path(str(config["run"])).expanduser()
    if not (run / "config.yaml").is_file():
        raise ConfigError(f"idm.train.reimagined.run={run} is not a vidar run folder (no config.yaml); give a "
                          "run trained with target=video or target=all")
    video_stage_weights(run, read_config(run))  # names the stages with weights when there are none


def load_reimagining(config) -> Reimagining | None:
    """The re-imagining `idm.train.reimagined` asks for, its run's video model loaded on the CPU; None when off."""
    require_video_run(config)
    if not enabled(config):
        return None
    module, cfg = load_video(config["run"], device="cpu")
    return Reimagining.from_run(config, module, cfg)


def train_idm(run: TrainSettings, run_dir: Path, spec: EmbodimentSpec,
              callbacks: Sequence[L.Callback] = ()) -> StageResult:
    """Train the inverse dynamics model on the target demonstrations (and `idm.train.extra_data`, mixed in
    proportion to size); score it on every split (idm/metrics.json).

    The splits are the training episodes, the held-out target episodes (`val`) and each named source of
    `data.idm_eval` (e.g. held-out clean, `unseen_background` and `randomized` simulator episodes).
    `idm.train.val_train_episodes` also validates that many training episodes (`idm/train_accuracy`).
    `callbacks` go to its trainer first (`run_stage`).
    """
    from vidar.idm.evaluate import write_idm_summary
    from vidar.idm.module import IDMModule

    training = IDMTraining(run, spec, run_dir)
    result = run_stage(training, run_dir / "idm", callbacks)
    if rank_zero_only.rank == 0:
        model = training.model
        if shards_parameters(run.runner.trainer.get("strategy")):  # the trained copy is left sharded: read the weights
            model = builders.build_idm(run.idm)
            load_weights(IDMModule(model), result.weights, training.identity)
        write_idm_summary(model, training.datamodule.split_datasets(), spec, result.folder / "metrics.json",
                          training.identity, batch_size=training.datamodule.batch_size)
    return result
