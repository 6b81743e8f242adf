"""What `train` reads from its config, typed and checked once at the command (`TrainSettings.from_config`).

vidar's own keys become frozen dataclasses here (`video`, each `stage`, the clip and loader keys of `data`,
`backbone.optim`, `idm.optim`, `idm.train`): a typo or a value of the wrong kind stops the run before anything
is collected or trained, naming the key. The plugin nodes (`backbone`, `idm`), the data sources (`data`) and
the Lightning nodes (`trainer`, `callbacks`, `logger`) travel as config nodes: their builders check them
(a plugin's parameters against its signature, the sources when they are opened, Hydra's `_target_`s when
they are instantiated). The defaults live in the YAML files only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, MissingMandatoryValue, OmegaConf

from vidar.errors import ConfigError
from vidar.training.schedules import SCHEDULES
from vidar.typed import as_mapping, typed, typed_value

TARGETS = ("video", "idm", "progress", "bc", "all")
STAGE_DATA = ("target", "mixture")


@dataclass(frozen=True)
class Optim:
    """AdamW with a linear warm-up (a backbone's or the IDM's `optim` node)."""

    lr: float
    warmup_steps: int
    weight_decay: float


@dataclass(frozen=True)
class VideoSettings:
    """The shared rectified-flow module's keys (`video` in conf/train.yaml, whose comments say what each does)."""

    timestep_sampler: str = field(metadata={"choices": ("uniform", "logit_normal")})
    timestep_shift: float
    logit_mean: float
    logit_std: float
    text_dropout: float
    guidance_scale: float
    sample_steps: int
    sampler: str = field(metadata={"choices": ("euler", "unipc")})
    sample_shift: float
    val_samples: int
    ema_decay: float | None
    state_conditioning: bool
    encoding_cache: Any = field(metadata={"choices": ("auto", True, False)})
    encoding_cache_dir: str


@dataclass(frozen=True)
class ClipData:
    """How clips and frames are cut from the data and batched (the loader keys of the `data` node)."""

    num_frames: int
    fps: int | float
    height: int
    width: int
    batch_size: int
    num_workers: int
    val_episodes: int
    samples_per_episode: int
    episode_cache_mb: int | float


@dataclass(frozen=True)
class VideoStage:
    """One video training stage (conf/stage/*.yaml): its data, its steps, its optimizer overrides."""

    name: str
    data: str = field(metadata={"choices": STAGE_DATA})
    max_steps: int
    max_minutes: float | None
    """A wall-clock budget for the stage's training (resumed runs count the minutes their checkpoint holds): it
    stops at whichever of `max_steps` and `max_minutes` comes first."""
    lr: float | None
    warmup_steps: int | None
    lr_decay: str = field(metadata={"choices": SCHEDULES})
    lr_cooldown: float
    """Under `lr_decay: cooldown`, the last fraction of the stage's budget (its steps or its minutes, whichever
    ends it) over which the rate falls linearly to 0."""

    def optim(self, backbone: Optim) -> Optim:
        """The stage's optimizer: its own lr and warm-up where set, else the backbone's."""
        return Optim(lr=self.lr if self.lr is not None else backbone.lr,
                     warmup_steps=self.warmup_steps if self.warmup_steps is not None else backbone.warmup_steps,
                     weight_decay=backbone.weight_decay)


@dataclass(frozen=True)
class IDMTrainSettings:
    """How the inverse dynamics model trains (`idm.train`)."""

    max_steps: int
    batch_size: int
    stride: int
    val_train_episodes: int
    extra_data: list[Any]
    augment: dict[str, Any] | None
    codec_round_trip: dict[str, Any] | None
    reimagined: dict[str, Any] | None = None


@dataclass(frozen=True)
class FrameTraining:
    """How a small model trains on the target's single frames (the progress, autoencoder and bc stages)."""

    max_steps: int
    batch_size: int
    stride: int
    lr: float
    warmup_steps: int
    weight_decay: float
    augment: dict[str, Any] | None


@dataclass(frozen=True)
class ProgressTrainSettings(FrameTraining):
    """How the progress reranker's model trains (`reranker.train` of conf/reranker/progress.yaml)."""

    width: int


@dataclass(frozen=True)
class AutoencoderTrainSettings(FrameTraining):
    """The frame autoencoder a latent backbone needs (`backbone.autoencoder` of conf/backbone/latent_dit.yaml),
    trained by the run's autoencoder stage when `backbone.pretrained` is null."""

    width: int
    latent_channels: int
    levels: int


@dataclass(frozen=True)
class BCTrainSettings(FrameTraining):
    """The direct visuomotor baseline (`bc` in conf/train.yaml): its model's size and how it trains."""

    chunk: int
    dim: int
    heads: int
    layers: int
    width: int


@dataclass(frozen=True)
class TrainSettings:
    """Everything `train` needs, resolved once from its config."""

    target: str
    seed: int
    video: VideoSettings
    clips: ClipData
    stages: tuple[VideoStage, ...]
    backbone_optim: Optim
    idm_optim: Optim
    idm_train: IDMTrainSettings
    progress: ProgressTrainSettings | None
    """The progress stage's settings when the run's reranker is `progress` (its model is part of the run)."""
    autoencoder: AutoencoderTrainSettings | None
    """The autoencoder stage's settings when the backbone has an `autoencoder` node and no `pretrained` one."""
    bc: BCTrainSettings
    backbone: DictConfig
    idm: DictConfig
    data: DictConfig
    runner: DictConfig
    """The Lightning nodes `trainer`, `callbacks` and `logger`, resolved (what `stages.build_trainer` reads)."""
    idm_beside_video: bool = False
    """The IDM trains in a second process beside the progress and video stages (`vidar.stages.beside`): the key
    `idm_beside_video=true` with `target=all`; the other targets train one model, with nothing beside it."""

    @classmethod
    def from_config(cls, cfg: DictConfig) -> TrainSettings:
        """The settings of a composed `train` config; a ConfigError names the first key that does not fit."""
        target = cfg.get("target")
        if target not in TARGETS:
            raise ConfigError(f"target={target!r} is not one of {', '.join(TARGETS)}")
        reranker = cfg.get("reranker") or {}
        progress = None
        if reranker.get("name") == "progress":
            progress = typed(ProgressTrainSettings, as_mapping(reranker.get("train")), "reranker.train")
        elif target == "progress":
            raise ConfigError("target=progress trains the progress reranker's model; choose it: reranker=progress")
        stages = tuple(typed(VideoStage, {"name": name, **as_mapping(node)}, f"stage.{name}")
                       for name, node in (as_mapping(cfg.get("stage"))).items())
        for stage in stages:
            if stage.max_minutes is not None and not stage.max_minutes > 0:
                raise ConfigError(f"stage.{stage.name}.max_minutes must be a positive number of minutes or null (no "
                                  f"time budget), got {stage.max_minutes}")
            if not 0.0 < stage.lr_cooldown <= 1.0:
                raise ConfigError(f"stage.{stage.name}.lr_cooldown is the fraction of the stage's budget the rate "
                                  f"decays over, in (0, 1]; got {stage.lr_cooldown}")
        runner = runner_nodes(cfg)
        beside = typed_value("idm_beside_video", cfg.get("idm_beside_video", False), "bool") and target == "all"
        if beside:
            check_beside(runner)
        return cls(
            target=target,
            seed=typed_seed(cfg.get("seed")),
            video=typed(VideoSettings, as_mapping(cfg.video), "video"),
            clips=typed(ClipData, as_mapping(cfg.data), "data", others=True),
            stages=stages,
            backbone_optim=typed(Optim, as_mapping(cfg.backbone.get("optim")), "backbone.optim"),
            idm_optim=typed(Optim, as_mapping(cfg.idm.get("optim")), "idm.optim"),
            idm_train=typed(IDMTrainSettings, as_mapping(cfg.idm.get("train")), "idm.train"),
            progress=progress,
            autoencoder=autoencoder_settings(cfg.backbone),
            bc=typed(BCTrainSettings, as_mapping(cfg.get("bc")), "bc"),
            backbone=cfg.backbone, idm=cfg.idm, data=cfg.data,
            runner=runner, idm_beside_video=beside,
        )


def check_beside(runner: DictConfig) -> None:
    """A ConfigError where `idm_beside_video=true` cannot work: a run of several processes or devices, or a
    simulator evaluation during the video stages (it decodes with the finished IDM)."""
    trainer = runner.trainer
    if isinstance(trainer.get("strategy"), DictConfig) or str(trainer.get("accelerator")) != "cpu" or \
            str(trainer.get("devices")) != "1":
        raise ConfigError(f"idm_beside_video=true shares one machine's CPU threads between two stages; it needs "
                          f"trainer=cpu (accelerator cpu, devices 1, no strategy), got accelerator "
                          f"{trainer.get('accelerator')}, devices {trainer.get('devices')}: set idm_beside_video=false")
    every = (runner.callbacks.get("aloha_eval") or {}).get("every_n_steps")
    if every is not None:
        raise ConfigError(f"callbacks.aloha_eval.every_n_steps={every} evaluates the policy during the video stages, "
                          "with the run's IDM, which idm_beside_video=true trains at the same time; set "
                          "callbacks.aloha_eval.every_n_steps=null or idm_beside_video=false")


def runner_nodes(cfg: DictConfig) -> DictConfig:
    """The resolved `trainer`, `callbacks` and `logger` nodes; a callback node without `_target_` (options set on
    a callback that the chosen `callbacks` preset does not define) is a ConfigError naming it."""
    runner = OmegaConf.create({key: resolved(cfg, key) for key in ("trainer", "callbacks", "logger")})
    callback_nodes(runner)
    return runner


def callback_nodes(runner: DictConfig) -> dict[str, DictConfig]:
    """`runner.callbacks` by name, the ones set to null left out; each must name its class in `_target_`."""
    nodes = {name: node for name, node in (runner.get("callbacks") or {}).items() if node is not None}
    for name, node in nodes.items():
        if not OmegaConf.is_dict(node) or "_target_" not in node:
            keys = sorted(node) if OmegaConf.is_dict(node) else node
            raise ConfigError(
                f"callbacks.{name} has no _target_ ({keys}): options were set on a callback that the chosen "
                f"callbacks preset does not define; choose a preset that has it (callbacks=sim_eval has "
                f"aloha_eval) or drop it with callbacks.{name}=null")
    return nodes


def resolved(cfg: DictConfig, key: str) -> Any:
    """cfg[key] as plain containers with every interpolation resolved; a mandatory value left unset (`???`) is a
    ConfigError naming it."""
    node = cfg.get(key)
    if not OmegaConf.is_config(node):
        return node
    try:
        return OmegaConf.to_container(node, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as err:
        raise ConfigError(f"{err.full_key} must be set (it is ??? in the config): give it on the command line, "
                          f"{err.full_key}=...") from err


def autoencoder_settings(backbone: DictConfig) -> AutoencoderTrainSettings | None:
    """What the run's autoencoder stage trains, or None when the backbone has its codec (or needs none)."""
    node = backbone.get("autoencoder")
    if node is None or (backbone.get("params") or {}).get("pretrained") is not None:
        return None
    return typed(AutoencoderTrainSettings, as_mapping(node), "backbone.autoencoder")


def typed_seed(value: Any) -> int:
    """The run's seed: a non-negative int."""
    seed = typed_value("seed", value, "int")
    if seed < 0:
        raise ConfigError(f"seed must be a non-negative int, got {seed}")
    return seed
