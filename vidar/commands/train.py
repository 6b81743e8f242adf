"""`python -m vidar train`: the video model stage by stage, then the inverse dynamics model."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from vidar import builders
from vidar.data.datamodule import FrameDataModule, VideoDataModule
from vidar.data.embodiment import get_embodiment
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.stages import RUN_CONFIG, StageResult, run_stage
from vidar.training.distributed import require_strategy
from vidar.video.cache import EncodingCache, backbone_key
from vidar.video.module import VideoDiffusionModule

log = logging.getLogger(__name__)

TARGETS = ("video", "idm", "all")
STAGE_DATA = ("target", "mixture")


GENERATORS = ("synthetic", "sim")


def generate_source(root: Path, generate: dict[str, Any]) -> None:
    """Make the missing episodes of a source: rendered synthetic ones, or scripted simulator demos.

    A lock file beside the folder makes concurrent processes (DDP ranks, SLURM tasks, parallel sweep
    jobs sharing a cache) take turns: the first one generates, the others then find the episodes made.
    """
    from filelock import FileLock

    root.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root.parent / f".{root.name}.lock")):
        _generate(root, generate)


def _generate(root: Path, generate: dict[str, Any]) -> None:
    settings = dict(generate)
    kind = settings.pop("kind", "synthetic")
    if kind == "synthetic":
        ensure_synthetic_dataset(root, **settings)
    elif kind == "sim":
        from vidar.sim.collect import collect_episodes

        collect_episodes(out=root, **settings)
    else:
        raise ConfigError(f"data generate.kind={kind!r} is not one of {', '.join(GENERATORS)}")


def prepare_source(source: DictConfig | dict) -> dict[str, Any]:
    """A data source {root, instruction, weight}; a source with `generate` is made on first use."""
    source = builders.plain(source)
    root = Path(str(source["root"])).expanduser()
    generate = source.get("generate")
    if generate:
        generate_source(root, generate)
    return {"root": str(root), "instruction": source.get("instruction"), "weight": source.get("weight")}


def target_source(data: DictConfig) -> dict[str, Any]:
    """The target demonstrations: data.root (+ data.generate, data.instruction)."""
    return prepare_source(
        {"root": data.root, "instruction": data.get("instruction"), "generate": data.get("generate")}
    )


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
    return [prepare_source(s) for s in mixture]


def video_datamodule(sources: list[dict[str, Any]], cfg: DictConfig) -> VideoDataModule:
    d = cfg.data
    return VideoDataModule(
        sources, num_frames=d.num_frames, fps=d.fps, height=d.height, width=d.width, batch_size=d.batch_size,
        num_workers=d.num_workers, val_episodes=d.val_episodes, samples_per_episode=d.samples_per_episode,
        seed=cfg.seed, embodiment=d.embodiment,
    )


def identity(node: DictConfig) -> dict[str, str]:
    """What a set of weights belongs to: the plugin name and its params."""
    return {"name": str(node.name), "params": json.dumps(builders.plain(node.get("params")) or {}, sort_keys=True)}


def video_module(cfg: DictConfig, backbone, stage: DictConfig) -> VideoDiffusionModule:
    """The shared video LightningModule for one stage: optimizer from the stage, else the backbone's optim node."""
    optim, v = cfg.backbone.get("optim") or {}, cfg.video

    def pick(key: str, default: float):
        return stage.get(key) if stage.get(key) is not None else optim.get(key, default)

    return VideoDiffusionModule(
        backbone, lr=pick("lr", 2e-5), warmup_steps=pick("warmup_steps", 200),
        weight_decay=optim.get("weight_decay", 0.1),
        timestep_sampler=v.timestep_sampler, timestep_shift=v.timestep_shift, logit_mean=v.logit_mean,
        logit_std=v.logit_std, text_dropout=v.text_dropout, guidance_scale=v.guidance_scale,
        sample_steps=v.sample_steps, sample_shift=v.sample_shift, fps=cfg.data.fps, val_samples=v.val_samples,
        encoding_cache=encoding_cache(cfg, backbone),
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
    results = []
    for name, stage in stages.items():
        module = video_module(cfg, backbone, stage)
        datamodule = video_datamodule(stage_sources(name, stage, cfg.data), cfg)
        results.append(run_stage(
            name, module, datamodule, run_dir / "video" / name,
            lambda folder, steps=stage.max_steps: builders.build_trainer(
                cfg, folder, steps, cfg.video.get("ema_decay"), model=backbone),
            identity(cfg.backbone),
        ))
    return results


def train_idm(cfg: DictConfig, run_dir: Path) -> StageResult:
    """Train the inverse dynamics model on the target demonstrations; score it on every split (idm/metrics.json).

    The splits are the training episodes, the held-out target episodes (`val`) and each named source of
    `data.idm_eval` (e.g. held-out clean, `unseen_background` and `randomized` simulator episodes).
    """
    from vidar.idm.module import IDMModule

    model = builders.build_idm(cfg.idm)
    optim, settings = cfg.idm.get("optim") or {}, cfg.idm.get("train") or {}
    from vidar.idm.evaluate import write_idm_summary

    d = cfg.data
    spec = get_embodiment(d.embodiment)
    module = IDMModule(model, lr=optim.get("lr", 5e-4), warmup_steps=optim.get("warmup_steps", 6000),
                       weight_decay=optim.get("weight_decay", 1e-2), gripper_indices=spec.gripper_indices)
    datamodule = FrameDataModule(
        [target_source(d)], height=d.height, width=d.width, batch_size=settings.get("batch_size", 32),
        num_workers=d.num_workers, val_episodes=d.val_episodes, stride=settings.get("stride", 1), seed=cfg.seed,
        embodiment=d.embodiment, augment=builders.plain(settings.get("augment")),
        eval_sources={name: prepare_source(source) for name, source in (d.get("idm_eval") or {}).items()},
    )
    result = run_stage(
        "idm", module, datamodule, run_dir / "idm",
        lambda folder: builders.build_trainer(cfg, folder, settings.get("max_steps", 1000), model=model),
        identity(cfg.idm),
    )
    if rank_zero_only.rank == 0:
        write_idm_summary(model, datamodule.split_datasets(), spec, result.folder / "metrics.json",
                          identity(cfg.idm), batch_size=datamodule.batch_size)
    return result


def train(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Train what `cfg.target` names, in `run_dir`; returns (and writes) a summary."""
    if cfg.target not in TARGETS:
        raise ConfigError(f"target={cfg.target!r} is not one of {', '.join(TARGETS)}")
    require_strategy(cfg.trainer.get("strategy"))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    run_dir.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"target": cfg.target, "run_dir": str(run_dir)}
    if cfg.target in ("video", "all"):
        summary["video"] = [r.__dict__ | {"folder": str(r.folder), "weights": str(r.weights)}
                            for r in train_video(cfg, run_dir)]
    if cfg.target in ("idm", "all"):
        r = train_idm(cfg, run_dir)
        summary["idm"] = r.__dict__ | {"folder": str(r.folder), "weights": str(r.weights)}
    if rank_zero_only.rank == 0:  # one writer under DDP
        (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2))
        OmegaConf.save(cfg, run_dir / RUN_CONFIG, resolve=False)
    return summary
