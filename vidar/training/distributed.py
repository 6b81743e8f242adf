"""The trainer's `strategy` node (conf/trainer/ddp.yaml, fsdp.yaml, deepspeed.yaml) as a Lightning strategy.

A strategy key set to `no_split_modules` (FSDP's `auto_wrap_policy`, `activation_checkpointing_policy`)
becomes the set of module classes of the model being trained that the model names in its
`_no_split_modules` (diffusers' and transformers' convention: the transformer blocks, e.g.
WanTransformerBlock), so FSDP shards and checkpoints whole blocks of any backbone.
"""

from __future__ import annotations

import importlib.util
import logging
from typing import Any

from hydra.utils import instantiate
from torch import nn

from vidar.errors import ConfigError

log = logging.getLogger(__name__)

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


def build_strategy(node: dict[str, Any], model: nn.Module | None) -> Any:
    """Instantiate a strategy node; `no_split_modules` values become the model's block classes."""
    require_strategy(node)
    node, blocks = dict(node), {}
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
