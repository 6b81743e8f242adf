"""Turn config nodes into objects: the one edge where plugins are created and Hydra `instantiate` is called."""

from __future__ import annotations

import inspect
import logging
from pathlib import Path
from typing import Any

import lightning as L
from hydra.utils import instantiate
from omegaconf import DictConfig

from vidar import registry
from vidar.backbones.base import Backbone
from vidar.errors import ConfigError, PluginError, VidarError
from vidar.nodes import plain

log = logging.getLogger(__name__)


def create_plugin(kind: str, node: DictConfig, interface: type) -> Any:
    """Create the plugin named by `node.name` with the keyword arguments `node.params`."""
    if "name" not in node:
        raise ConfigError(f"the {kind} config has no `name`; choose one with {kind}=NAME (see `python -m vidar list`)")
    params = plain(node.get("params")) or {}
    factory = registry.load(kind, node.name)
    try:
        inspect.signature(factory).bind(**params)
    except TypeError as exc:  # only a signature mismatch is the config's fault
        raise ConfigError(f"{kind} '{node.name}' does not accept its params {sorted(params)}: {exc}") from exc
    except ValueError:  # no signature to check (a builtin): let the call say
        pass
    try:
        obj = factory(**params)
    except VidarError:
        raise
    except Exception as exc:  # a bug or bad value inside the plugin: name it, keep its own message
        entry = registry.get_entry(kind, node.name)
        raise PluginError(f"{kind} '{node.name}' from distribution '{entry.distribution}' failed to build: "
                          f"{type(exc).__name__}: {exc}") from exc
    if not isinstance(obj, interface):
        entry = registry.get_entry(kind, node.name)
        raise PluginError(
            f"{kind} '{node.name}' from distribution '{entry.distribution}' built a {type(obj).__name__}, "
            f"not a {interface.__module__}.{interface.__name__}"
        )
    try:  # so the checks at its boundary can name the plugin and its distribution
        obj.plugin_entry = registry.get_entry(kind, node.name)
    except AttributeError:  # a class with __slots__ or a read-only attribute: messages name its type instead
        pass
    return obj


def build_backbone(node: DictConfig) -> Backbone:
    """The video backbone chosen by `backbone=NAME`."""
    return create_plugin("backbone", node, Backbone)


def build_idm(node: DictConfig, embodiment: Any = None):
    """The inverse dynamics model chosen by `idm=NAME`; `idm.params.action_dim: null` takes the action size of
    `embodiment` (a name or spec; `train` fills it in from the target data before saving the run's config)."""
    from omegaconf import OmegaConf, open_dict

    from vidar.embodiment import get_embodiment
    from vidar.idm.base import InverseDynamics

    params = node.get("params") or {}
    if "action_dim" in params and params.get("action_dim") is None:
        if embodiment is None:
            raise ConfigError("idm.params.action_dim is null and no embodiment gives it; set idm.params.action_dim "
                              "or build the IDM for a target embodiment")
        node = OmegaConf.create(plain(node))
        with open_dict(node):
            node.params.action_dim = get_embodiment(embodiment).action_dim
    return create_plugin("idm", node, InverseDynamics)


def build_reranker(node: DictConfig):
    """The reranker chosen by `reranker=NAME`."""
    from vidar.rerank.base import Reranker

    return create_plugin("reranker", node, Reranker)


def build_logger(cfg: DictConfig, save_dir: Path):
    """The configured Lightning logger (csv by default), writing under `save_dir`."""
    if cfg.get("logger") is None:
        return False
    try:
        return instantiate(cfg.logger, save_dir=str(save_dir))
    except Exception as exc:  # a missing optional dependency keeps its install hint
        raise ConfigError(f"cannot create logger {cfg.logger.get('_target_')}: {exc}") from exc


def build_callbacks(cfg: DictConfig, checkpoint_dir: Path, ema_decay: float | None = None) -> list[L.Callback]:
    """The configured callbacks; the checkpoint callback writes into `checkpoint_dir`."""
    callbacks = []
    for name, node in (cfg.get("callbacks") or {}).items():
        if node is None:
            continue
        extra = {"dirpath": str(checkpoint_dir)} if name == "checkpoint" else {}
        callbacks.append(instantiate(node, **extra))
    if ema_decay:
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=float(ema_decay)))
    return callbacks


def build_trainer(
    cfg: DictConfig, stage_dir: Path, max_steps: int, ema_decay: float | None = None, model: Any = None
) -> L.Trainer:
    """A Lightning Trainer for one stage: logs, checkpoints and samples under `stage_dir`.

    A `trainer.strategy` node (trainer=ddp|fsdp|deepspeed) is built by `vidar.training.distributed`;
    `model` is what FSDP wraps block by block (the backbone or the IDM).
    """
    from vidar.training.distributed import build_strategy

    node = plain(cfg.trainer)
    overrides: dict[str, Any] = {"default_root_dir": str(stage_dir)}
    if int(node.get("max_steps", -1)) < 0:
        overrides["max_steps"] = int(max_steps)
    callbacks = build_callbacks(cfg, stage_dir / "checkpoints", ema_decay)
    if isinstance(node.get("strategy"), dict):
        wait_s = sum(float(getattr(callback, "wait_budget_s", 0.0)) for callback in callbacks)
        overrides["strategy"] = build_strategy(node.pop("strategy"), model, extra_wait_s=wait_s)
    if node.get("enable_progress_bar", True):
        from vidar.callbacks.progress import StepProgressBar

        callbacks.append(StepProgressBar())
    return instantiate(node, logger=build_logger(cfg, stage_dir), callbacks=callbacks, **overrides)
