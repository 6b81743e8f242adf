"""Data sources of a run: where episodes live, made on first use (synthetic or simulator demos).

Library code (commands and policies both find a run's data through it): `prepare_source` turns a
source node {root, instruction, weight, generate} into a plain dict, generating missing episodes.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from vidar.errors import ConfigError
from vidar.nodes import plain

log = logging.getLogger(__name__)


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
        from vidar.data.synthetic import ensure_synthetic_dataset

        ensure_synthetic_dataset(root, **settings)
    elif kind == "sim":
        from vidar.sim.collect import collect_episodes

        collect_episodes(out=root, **settings)
    else:
        raise ConfigError(f"data generate.kind={kind!r} is not one of {', '.join(GENERATORS)}")


def prepare_source(source: DictConfig | dict) -> dict[str, Any]:
    """A data source {root, instruction, weight}; a source with `generate` is made on first use."""
    source = plain(source)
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


DEFAULT_CAMERA = (120, 160)
"""The simulator's default per-camera size (`collect`, `data=sim`)."""


def camera_size(data: DictConfig) -> tuple[int, int]:
    """(height, width) of the cameras in a run's target episodes: what a policy renders to match training.

    Read from the first target episode file when there is one, else from the simulator's `data.generate`.
    """
    from vidar.data.hdf5 import list_episodes, read_episode_meta

    root = Path(str(data.root)).expanduser()
    files = list_episodes(root) if root.is_dir() else []
    if files:
        shapes = read_episode_meta(files[0]).get("image_shapes") or {}
        if shapes:
            height, width = next(iter(shapes.values()))[1:3]
            return int(height), int(width)
    generate = plain(data.get("generate")) or {}
    if generate.get("height") and generate.get("width"):
        return int(generate["height"]), int(generate["width"])
    log.warning("cannot tell the camera size of the episodes in %s; rendering at the simulator's default %dx%d "
                "(set the policy's camera_height / camera_width to the size the training episodes were recorded at)",
                root, *DEFAULT_CAMERA)
    return DEFAULT_CAMERA
