"""Turn plugin config nodes into objects (backbone, IDM, reranker): the one edge where plugins are created.

A stage's trainer, logger and callbacks are built by `vidar.stages`, policies by `vidar.policies.base`."""

from __future__ import annotations

import inspect
import logging
from typing import Any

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


def build_test_time_reranker(node: DictConfig | dict | None, run: str | None = None):
    """The reranker a policy's node names, or None for `none` or null: no test-time scaling (K = 1 needs none).

    A reranker that reads a trained part of a run (`progress`: its `run` parameter) is given `run`, the policy's
    run, when its node leaves `run` unset.
    """
    if node is None or node.get("name") in (None, "none"):
        return None
    from omegaconf import OmegaConf, open_dict

    node = OmegaConf.create(plain(node))
    if run is not None and "run" in _parameters(registry.load("reranker", node.name)):
        with open_dict(node):
            params = node.setdefault("params", {})
            if params.get("run") is None:
                params.run = str(run)
    return build_reranker(node)


def _parameters(factory: Any) -> set[str]:
    """The keyword parameters a plugin factory takes (none when it has no signature to read)."""
    try:
        return set(inspect.signature(factory).parameters)
    except (TypeError, ValueError):
        return set()
