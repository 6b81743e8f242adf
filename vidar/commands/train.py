"""`python -m vidar train`: the inverse dynamics model, then the video model stage by stage, then the policy's score."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf, open_dict

from vidar import builders
from vidar.atomic import write_json
from vidar.data.datamodule import FrameDataModule, VideoDataModule
from vidar.data.sources import prepare_source, target_embodiment, target_source
from vidar.embodiment import EmbodimentSpec, is_simulator
from vidar.errors import ConfigError
from vidar.runs import EMBODIMENT_RECORD, identity, video_module
from vidar.checkpoints import RUN_CONFIG, load_weights
from vidar.stages import StageResult, build_trainer, run_stage
from vidar.training.distributed import require_strategy, shards_parameters
from vidar.video.cache import EncodingCache, backbone_key

log = logging.getLogger(__name__)

TARGETS = ("video", "idm", "all")
STAGE_DATA = ("target", "mixture")


def stage_sources(name: str, stage: DictConfig, data: DictConfig) -> list[dict[str, Any]]:
    """The data sources a stage trains on."""
    which = stage.get("data", "target")
    if which not in STAGE_DATA:
        raise ConfigError(f"stage.{name}.data={which!r} is not one of {', '.join(STAGE_DATA)}")
    if which == "target":
        return [target_source(data)]
    mixture = data.get("mixture") or []
    if not mixture:
        raise ConfigError(
            f"stage {name} trains on data.mixture, which is empty; list datasets in data.mixture "
            "or leave the stage out: stage=[finetune]"
        )
    return [prepare_source(s, data) for s in mixture]


def video_datamodule(sources: list[dict[str, Any]], cfg: DictConfig) -> VideoDataModule:
    d = cfg.data
    return VideoDataModule(
        sources, num_frames=d.num_frames, fps=d.fps, height=d.height, width=d.width, batch_size=d.batch_size,
        num_workers=d.num_workers, val_episodes=d.val_episodes, samples_per_episode=d.samples_per_episode,
        seed=cfg.seed, episode_cache_mb=d.get("episode_cache_mb", 0),
    )


def encoding_cache(cfg: DictConfig, backbone) -> EncodingCache | None:
    """The disk cache of latents and text embeddings that `video.encoding_cache` asks for (auto: frozen encoders)."""
    setting = cfg.video.get("encoding_cache", "auto")
    if setting not in ("auto", True, False):
        raise ConfigError(f"video.encoding_cache must be auto, true or false, got {setting!r}")
    if setting is False or (setting == "auto" and not backbone.frozen_encoders):
        return None
    if not backbone.frozen_encoders:
        raise ConfigError(f"video.encoding_cache=true needs a backbone with frozen encoders; backbone="
                          f"{cfg.backbone.name} trains its encoder, so its latents change: set video.encoding_cache=false")
    node = builders.plain(cfg.backbone)
    folder = cfg.video.get("encoding_cache_dir") or Path(os.environ.get("VIDAR_CACHE", "~/.cache/vidar")) / "encodings"
    return EncodingCache(folder, backbone_key(node), identity=node)


def train_video(cfg: DictConfig, run_dir: Path) -> list[StageResult]:
    """Run cfg.stage in order; each stage starts from the weights the previous one left in the module."""
    stages = cfg.get("stage") or {}
    if not stages:
        raise ConfigError("no training stage configured; choose some with stage=[pretrain,finetune]")
    backbone = builders.build_backbone(cfg.backbone)
    fresh_each_stage = shards_parameters(cfg.trainer.get("strategy"))
    results = []
    for name, stage in stages.items():
        if fresh_each_stage and results:  # FSDP / ZeRO-3 left the last stage's model sharded in place
            backbone = builders.build_backbone(cfg.backbone)
        module = video_module(cfg, backbone, stage, encoding_cache(cfg, backbone))
        if fresh_each_stage and results:
            load_weights(module, results[-1].weights, identity(cfg.backbone))
        datamodule = video_datamodule(stage_sources(name, stage, cfg.data), cfg)
        results.append(run_stage(
            name, module, datamodule, run_dir / "video" / name,
            lambda folder, steps=stage.max_steps: build_trainer(
                cfg, folder, steps, cfg.video.get("ema_decay"), model=backbone),
            identity(cfg.backbone),
        ))
    return results


def train_idm(cfg: DictConfig, run_dir: Path, spec: EmbodimentSpec | None = None) -> StageResult:
    """Train the inverse dynamics model on the target demonstrations (and `idm.train.extra_data`, mixed in
    proportion to size); score it on every split (idm/metrics.json).

    The splits are the training episodes, the held-out target episodes (`val`) and each named source of
    `data.idm_eval` (e.g. held-out clean, `unseen_background` and `randomized` simulator episodes).
    `idm.train.val_train_episodes` also validates that many training episodes (`idm/train_accuracy`).
    """
    from vidar.idm.module import IDMModule

    model = builders.build_idm(cfg.idm)
    optim, settings = cfg.idm.get("optim") or {}, cfg.idm.get("train") or {}
    from vidar.idm.evaluate import write_idm_summary

    d = cfg.data
    spec = spec if spec is not None else target_embodiment(d)
    module = IDMModule(model, lr=optim.get("lr", 5e-4), warmup_steps=optim.get("warmup_steps", 6000),
                       weight_decay=optim.get("weight_decay", 1e-2), gripper_indices=spec.gripper_indices,
                       tolerances=spec.tolerances.tolist())
    extra = [prepare_source(source, d) for source in settings.get("extra_data") or []]
    datamodule = FrameDataModule(
        [target_source(d), *extra], height=d.height, width=d.width, batch_size=settings.get("batch_size", 32),
        num_workers=d.num_workers, val_episodes=d.val_episodes, stride=settings.get("stride", 1), seed=cfg.seed,
        embodiment=spec, augment=builders.plain(settings.get("augment")),
        eval_sources={name: prepare_source(source, d) for name, source in (d.get("idm_eval") or {}).items()},
        episode_cache_mb=d.get("episode_cache_mb", 0), val_train_episodes=settings.get("val_train_episodes", 0),
    )
    result = run_stage(
        "idm", module, datamodule, run_dir / "idm",
        lambda folder: build_trainer(cfg, folder, settings.get("max_steps", 1000), model=model),
        identity(cfg.idm),
    )
    if rank_zero_only.rank == 0:
        if shards_parameters(cfg.trainer.get("strategy")):  # the trained copy is left sharded: read the weights
            model = builders.build_idm(cfg.idm)
            load_weights(IDMModule(model), result.weights, identity(cfg.idm))
        write_idm_summary(model, datamodule.split_datasets(), spec, result.folder / "metrics.json",
                          identity(cfg.idm), batch_size=datamodule.batch_size)
    return result


def evaluations(run_dir: Path) -> list[dict[str, Any]]:
    """The latest simulator evaluation of each stage of a run (the callback's eval/step_*/results.json)."""
    found = []
    for folder in [run_dir / "idm", *sorted((run_dir / "video").glob("*"))]:
        latest = sorted(folder.glob("eval/step_*/results.json"))
        if latest:
            results = json.loads(latest[-1].read_text())
            found.append({"stage": folder.name, "folder": str(latest[-1].parent), **{
                k: results[k] for k in ("policy", "task", "split", "episodes", "success_rate")}})
    return found


def for_embodiment(cfg: DictConfig, spec: EmbodimentSpec) -> None:
    """Fit the run's config to its target embodiment: the IDM's action size, and no simulator work for a robot the
    ALOHA simulator does not run (its held-out splits, its evaluation callback, simulator-made pre-training
    sources are dropped, each with one line saying why)."""
    with open_dict(cfg):
        params = cfg.idm.setdefault("params", {})
        if params.get("action_dim") is None:
            params.action_dim = spec.action_dim
        elif int(params.action_dim) != spec.action_dim:
            raise ConfigError(f"idm.params.action_dim={params.action_dim} but the target embodiment {spec.name!r} has "
                              f"{spec.action_dim} actions ({', '.join(spec.action_names[:4])}, ...); leave "
                              "idm.params.action_dim=null to take the target's")
        if spec.action_dim < 1 and cfg.target in ("idm", "all"):
            raise ConfigError(f"the target data ({cfg.data.root}) stores no actions, so no IDM can learn them; train "
                              "the video model only (target=video), or point data.root at episodes with actions")
        if is_simulator(spec):
            return
        why = f"the target embodiment {spec.name!r} is not the simulator's ({cfg.data.root})"
        if (cfg.get("callbacks") or {}).get("aloha_eval") is not None:
            log.info("no ALOHA simulator evaluation: %s", why)
            cfg.callbacks.aloha_eval = None
        if cfg.data.get("idm_eval"):
            log.info("no simulator held-out IDM splits (data.idm_eval): %s", why)
            cfg.data.idm_eval = None
        mixture = list(cfg.data.get("mixture") or [])
        kept = [s for s in mixture if ((s.get("generate") or {}).get("kind")) != "sim"]
        if len(kept) < len(mixture):
            log.info("pre-training leaves out %d simulator-made ALOHA source(s) of data.mixture: %s (list them in "
                     "data.mixture with their `generate` to pre-train on them anyway, after collecting them with "
                     "`python -m vidar collect`)", len(mixture) - len(kept), why)
            cfg.data.mixture = kept
        if not kept and "pretrain" in (cfg.get("stage") or {}) and cfg.stage.pretrain.get("data") == "mixture":
            log.info("no pre-training stage: data.mixture is empty for %s", spec.name)
            del cfg.stage["pretrain"]


def needs_simulator(cfg: DictConfig) -> bool:
    """Whether the run renders in the MuJoCo simulator: its evaluation callback, or data it must collect first."""
    if (cfg.get("callbacks") or {}).get("aloha_eval") is not None:
        return True
    sources = [cfg.data, *(cfg.data.get("mixture") or []), *(cfg.data.get("idm_eval") or {}).values()]
    return any((s.get("generate") or {}).get("kind") == "sim" and not Path(str(s.root)).expanduser().is_dir()
               for s in sources if s.get("root") is not None)


def require_simulator() -> None:
    """A ConfigError saying how to fix it when MuJoCo cannot be imported or cannot render offscreen."""
    try:
        from vidar.sim.env import check_rendering
    except (ImportError, RuntimeError) as err:  # mujoco refuses a bad MUJOCO_GL on import
        raise ConfigError(f"this run renders in the MuJoCo simulator, which cannot be imported ({err}); set MUJOCO_GL"
                          "=egl or osmesa, or drop the simulator evaluation (callbacks=default)") from err
    check_rendering()


def preflight(cfg: DictConfig) -> None:
    """Check what every stage of the run needs before the first starts, so a run that cannot finish stops in
    seconds with the error it would reach later: the backbone's weights folder and its parts (without loading
    them), and each pre-training source's folder (or how to make it). The simulator is tried once the config
    fits the embodiment (`needs_simulator`)."""
    if cfg.target not in ("video", "all"):
        return
    from vidar import registry

    factory = registry.load("backbone", cfg.backbone.name)
    check = getattr(factory, "preflight", None)
    if callable(check):
        check(**(builders.plain(cfg.backbone.get("params")) or {}))
    for name, stage in (cfg.get("stage") or {}).items():
        if stage.get("data", "target") != "mixture":
            continue
        for source in cfg.data.get("mixture") or []:
            root = Path(str(source.root)).expanduser()
            if not source.get("generate") and not root.is_dir():
                raise ConfigError(f"stage {name} trains on data.mixture, whose source {root} does not exist and has "
                                  "no `generate`; download it there, fix its root, or leave the stage out")


def train(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Train what `cfg.target` names, in `run_dir`; returns (and writes) a summary."""
    if cfg.target not in TARGETS:
        raise ConfigError(f"target={cfg.target!r} is not one of {', '.join(TARGETS)}")
    require_strategy(cfg.trainer.get("strategy"))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    run_dir.mkdir(parents=True, exist_ok=True)
    preflight(cfg)  # before any data is collected or any stage trains
    spec = target_embodiment(cfg.data)  # collects the target's episodes first when they are missing
    for_embodiment(cfg, spec)
    if needs_simulator(cfg):  # once the config fits the embodiment: a robot the simulator does not run needs none
        require_simulator()
    if rank_zero_only.rank == 0:  # written first, so a run still training can be generated from and evaluated
        OmegaConf.save(cfg, run_dir / RUN_CONFIG, resolve=False)
        write_json(run_dir / EMBODIMENT_RECORD, spec.to_dict())
    summary: dict[str, Any] = {"target": cfg.target, "run_dir": str(run_dir)}
    if cfg.target in ("idm", "all"):  # first: the video stages' simulator evaluation decodes with this IDM
        r = train_idm(cfg, run_dir, spec)
        summary["idm"] = r.__dict__ | {"folder": str(r.folder), "weights": str(r.weights)}
    if cfg.target in ("video", "all"):
        summary["video"] = [r.__dict__ | {"folder": str(r.folder), "weights": str(r.weights)}
                            for r in train_video(cfg, run_dir)]
    if rank_zero_only.rank == 0:  # one writer under DDP
        summary["evaluations"] = evaluations(run_dir)
        write_json(run_dir / "train_summary.json", summary)
        for line in summary["evaluations"]:
            print(f"{line['policy']} on {line['task']}/{line['split']}: success rate {line['success_rate']:.2f} over "
                  f"{line['episodes']} episodes (rollout videos: {line['folder']}/videos)")
    return summary
