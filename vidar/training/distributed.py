"""The trainer's `strategy` node (conf/trainer/ddp.yaml, fsdp.yaml, deepspeed.yaml) as a Lightning strategy.

A strategy key set to `no_split_modules` (FSDP's `auto_wrap_policy`, `activation_checkpointing_policy`)
becomes the set of module classes of the model being trained that the model names in its
`_no_split_modules` (diffusers' and transformers' convention: the transformer blocks, e.g.
WanTransformerBlock), so FSDP shards and checkpoints whole blocks of any backbone.

`timeout_s` is how long a collective (a gradient all-reduce, a barrier) waits for the other ranks: `auto`
is PyTorch's default (30 min) plus the longest wait the training's callbacks announce (`wait_budget_s`:
the simulator evaluation, which rank 0 runs alone under DDP while the others wait at a barrier).
"""

from __future__ import annotations

import datetime
import importlib.util
import logging
from collections.abc import Callable
from typing import Any, TypeVar

from hydra.utils import instantiate
from torch import nn
from torch.distributed.constants import default_pg_timeout

from vidar.errors import ConfigError

log = logging.getLogger(__name__)
T = TypeVar("T")

NO_SPLIT_MODULES = "no_split_modules"


def block_classes(model: nn.Module) -> set[type[nn.Module]]:
    """The classes of `model`'s submodules named by the `_no_split_modules` of any of its submodules."""
    names = {name for m in model.modules() for name in (getattr(m, "_no_split_modules", None) or ())}
    return {type(m) for m in model.modules() if type(m).__name__ in names}


def require_strategy(strategy: Any) -> None:
    """Fail before any work when the configured strategy needs a package that is not installed."""
    target = str(strategy.get("_target_", "")) if hasattr(strategy, "get") else ""
    if target.endswith("DeepSpeedStrategy") and importlib.util.find_spec("deepspeed") is None:
        raise ConfigError('trainer=deepspeed needs DeepSpeed, which is not installed: pip install "vidar[deepspeed]"')


def collective_timeout(value: Any, extra_wait_s: float = 0.0) -> datetime.timedelta:
    """`timeout_s` (seconds, or `auto`/null: PyTorch's default) plus `extra_wait_s` when auto."""
    if value in (None, "auto"):
        return default_pg_timeout + datetime.timedelta(seconds=float(extra_wait_s))
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        seconds = -1.0
    if not seconds > 0:
        raise ConfigError(f"trainer.strategy.timeout_s must be a positive number of seconds or auto, got {value!r}")
    if seconds < extra_wait_s:
        log.warning("trainer.strategy.timeout_s=%s is shorter than the %.0f s the callbacks may keep ranks waiting "
                    "(the simulator evaluation); a rank may time out while rank 0 evaluates", value, extra_wait_s)
    return datetime.timedelta(seconds=seconds)


def build_strategy(node: dict[str, Any], model: nn.Module | None, extra_wait_s: float = 0.0) -> Any:
    """Instantiate a strategy node; `no_split_modules` values become the model's block classes, `timeout_s` the
    collectives' timeout (`extra_wait_s`: how long callbacks may keep ranks waiting, added to `auto`)."""
    require_strategy(node)
    node, blocks = dict(node), {}
    blocks["timeout"] = collective_timeout(node.pop("timeout_s", "auto"), extra_wait_s)
    for key in [k for k, v in node.items() if v == NO_SPLIT_MODULES]:
        del node[key]
        blocks[key] = block_classes(model) if model is not None else set()
        if not blocks[key]:  # e.g. an IDM: FSDP then shards the whole model as one unit
            log.warning("trainer.strategy.%s=%s: %s names no `_no_split_modules` blocks; using none", key,
                        NO_SPLIT_MODULES, type(model).__name__)
            blocks[key] = None
        else:
            log.info("trainer.strategy.%s: %s", key, ", ".join(sorted(c.__name__ for c in blocks[key])))
    return instantiate({**node, "_partial_": True})(**blocks)


def shards_parameters(strategy: Any) -> bool:
    """Whether a `trainer.strategy` node (before any trainer exists) shards parameters: FSDP or ZeRO-3.

    Such a strategy wraps the model's blocks in place and leaves them sharded after `fit`, so a model is
    trained under it once: the next stage (or any later use) starts from a fresh model and the saved weights.
    """
    target = str(strategy.get("_target_", "")) if hasattr(strategy, "get") else ""
    return target.endswith("FSDPStrategy") or (target.endswith("DeepSpeedStrategy") and strategy.get("stage") == 3)


def sharded(trainer: Any) -> bool:
    """Whether ranks hold parameter shards, so every rank must take part in each forward pass (FSDP, ZeRO-3)."""
    from lightning.pytorch.strategies import DeepSpeedStrategy, FSDPStrategy

    strategy = trainer.strategy
    return isinstance(strategy, FSDPStrategy) or (isinstance(strategy, DeepSpeedStrategy)
                                                  and bool(getattr(strategy, "zero_stage_3", False)))


def clip_gradients(module: Any, optimizer: Any, value: float | None, algorithm: str | None) -> None:
    """Lightning's gradient clipping; under FSDP through FSDP's own `clip_grad_norm_` (Lightning refuses it there)."""
    from lightning.pytorch.strategies import FSDPStrategy

    if value and isinstance(module.trainer.strategy, FSDPStrategy):
        if algorithm not in (None, "norm"):
            raise ConfigError(f"trainer.gradient_clip_algorithm={algorithm} is not supported with trainer=fsdp; use norm")
        module.trainer.model.clip_grad_norm_(float(value))  # a collective over the shards: every rank calls it
        return
    module.clip_gradients(optimizer, gradient_clip_val=value, gradient_clip_algorithm=algorithm)


def in_every_rank_forward(trainer: Any, work: Callable[[], T]) -> T:
    """`work()` on every rank, where sharded weights can be used outside a training or validation step.

    FSDP gathers its root unit's parameters only inside the root's forward (Lightning runs training and
    validation steps there), so under FSDP `work` runs as the root's forward; the inner units (the
    backbone's blocks) gather theirs as they run, which is why every rank must do the same work. ZeRO-3
    gathers in each module's own forward, so `work` runs as it is.
    """
    from lightning.pytorch.strategies import FSDPStrategy

    if not isinstance(trainer.strategy, FSDPStrategy):
        return work()
    module = trainer.lightning_module
    forward = module.forward

    def as_forward(*_: Any, **__: Any) -> T:
        module.forward = forward
        return work()

    module.forward = as_forward
    try:
        return trainer.model()
    finally:
        module.forward = forward
