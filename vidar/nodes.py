"""Config nodes as plain Python: what checkpoints, plugins and JSON files are given instead of OmegaConf objects."""

from __future__ import annotations

from typing import Any

from omegaconf import OmegaConf


def plain(node: Any) -> Any:
    """A config node as plain Python containers (safe for checkpoints loaded with weights_only); others as they are."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
