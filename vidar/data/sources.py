"""Data sources of a run: where episodes live, made on first use (synthetic or simulator demos).

Library code (commands and policies both find a run's data through it): `prepare_source` turns a
source node {root, instruction, weight, format, cameras, episodes, generate} into a plain dict,
generating missing episodes.
"""

from __future__ import annotations

import inspect
import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from vidar import registry, rendering
from vidar.errors import ConfigError
from vidar.nodes import plain

log = logging.getLogger(__name__)


def generate_source(root: Path, generate: dict[str, Any]) -> None:
    """Make the missing episodes of a source with the generator `generate.kind` names (`vidar.generators`:
    `synthetic`, rendered by numpy, and `sim`, scripted demos from the simulator, built in).

    A lock file beside the folder makes concurrent processes (DDP ranks, SLURM tasks, parallel sweep
    jobs sharing a cache) take turns: the first one generates, the others then find the episodes made.
    """
    from filelock import FileLock

    root.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(root.parent / f".{root.name}.lock")):
        _generate(root, generate)


def _generate(root: Path, generate: dict[str, Any]) -> None:
    settings = dict(generate)
    kind = str(settings.pop("kind", "synthetic"))
    known = registry.list_names("generator")
    if kind not in known:
        raise ConfigError(f"data generate.kind={kind!r} is not one of {', '.join(known)} (episode generators "
                          "register under the entry-point group vidar.generators)")
    generator = registry.load("generator", kind)
    try:
        inspect.signature(generator).bind(root, **settings)
    except TypeError as exc:  # a key another generator takes (e.g. the simulator's `task` for synthetic)
        raise ConfigError(f"data generate (kind={kind}) has keys {sorted(settings)} that its generator does not take "
                          f"({exc}); give it only its own keys") from exc
    except ValueError:  # no signature to check: let the call say
        pass
    generator(root, **settings)


SOURCE_KEYS = ("instruction", "weight", "format", "cameras", "episodes", "embodiment", "robot", "keys")
"""What a source node may say besides its `root` and `generate` (see vidar.data.datamodule.parse_sources)."""


def is_lerobot(root: Path, format: str | None) -> bool:
    """Whether a source is a LeRobot dataset (said, or found): `generate` only makes HDF5 episodes, never into one."""
    from vidar.data.formats import LEROBOT_INFO

    if format == "lerobot" or (format in (None, "auto") and (root / LEROBOT_INFO).is_file()):
        log.info("%s is a LeRobot dataset: its `generate` settings are not used (they make ACT HDF5 episodes)", root)
        return True
    return False


def prepare_source(source: DictConfig | dict, data: DictConfig | None = None) -> dict[str, Any]:
    """A data source {root, instruction, weight, format, cameras, episodes}; one with `generate` is made on first use.

    With the run's `data` node given, a source that sets no `cameras` uses data.cameras.
    """
    source = plain(source)
    if data is not None and source.get("cameras") is None:
        source["cameras"] = plain(data.get("cameras"))
    root = Path(str(source["root"])).expanduser()
    unknown = sorted(set(source) - {"root", "generate", *SOURCE_KEYS})
    if unknown:
        raise ConfigError(f"data source {root} has unknown keys {unknown}; allowed: root, generate, "
                          f"{', '.join(SOURCE_KEYS)}")
    generate = source.get("generate")
    if generate and not is_lerobot(root, source.get("format")):
        generate_source(root, generate)
    return {"root": str(root), **{key: plain(source.get(key)) for key in SOURCE_KEYS}}


def target_source(data: DictConfig) -> dict[str, Any]:
    """The target demonstrations: data.root (+ data.generate, instruction, format, cameras, episodes, embodiment,
    robot, keys)."""
    return prepare_source({"root": data.root, "generate": data.get("generate"),
                           **{key: data.get(key) for key in SOURCE_KEYS if key != "weight"}})


def source_episodes(source: dict[str, Any], embodiment: Any = None) -> list[Any]:
    """The episodes of a prepared source as EpisodeRefs, in any format; `embodiment` is the default for a
    source that names none (None: the data's own)."""
    from vidar.data.episode_ref import AUTO
    from vidar.data.formats import open_episodes

    own = source.get("embodiment")
    return open_episodes(source["root"], source.get("format") or "auto", source.get("cameras"),
                         source.get("episodes"), embodiment if own in (None, AUTO) else own,
                         source.get("robot"), source.get("keys"))


def target_episodes(data: DictConfig) -> list[Any]:
    """The target demonstrations as EpisodeRefs (made first when data.generate says how)."""
    return source_episodes(target_source(data))


def target_embodiment(data: DictConfig, episodes: list[Any] | None = None) -> Any:
    """The target's embodiment: data.embodiment when it names one, else the target episodes' own, which must
    agree (an IDM and a policy act for one robot). Made first when data.generate says how."""
    from vidar.embodiment import get_embodiment

    episodes = target_episodes(data) if episodes is None else episodes
    if not episodes:
        named = data.get("embodiment")
        return get_embodiment(named if named not in (None, "auto") else "aloha")
    specs = {}
    for episode in episodes:
        specs.setdefault(episode.embodiment().action_names, (episode, episode.embodiment()))
    if len(specs) > 1:
        (a, sa), (b, sb) = list(specs.values())[:2]
        raise ConfigError(f"the target episodes hold more than one robot: {a.label} is {sa.name!r} "
                          f"({sa.action_dim} actions), {b.label} is {sb.name!r} ({sb.action_dim}); the IDM and the "
                          "policy act for one robot: point data.root at one robot's episodes")
    return next(iter(specs.values()))[1]


def camera_size(data: DictConfig) -> tuple[int, int]:
    """(height, width) of the cameras in a run's target episodes: what a policy renders to match training.

    Read from the first target episode when there is one, else from the simulator's `data.generate`.
    """
    from vidar.data.formats import open_episodes

    root = Path(str(data.root)).expanduser()
    episodes = open_episodes(root, data.get("format") or "auto") if root.is_dir() and any(root.iterdir()) else []
    if episodes:
        shapes = episodes[0].meta().get("image_shapes") or {}
        if shapes:
            height, width = next(iter(shapes.values()))[1:3]
            return int(height), int(width)
    generate = plain(data.get("generate")) or {}
    if generate.get("height") and generate.get("width"):
        return int(generate["height"]), int(generate["width"])
    log.warning("cannot tell the camera size of the episodes in %s; rendering at the simulator's default %dx%d "
                "(set the policy's camera_height / camera_width to the size the training episodes were recorded at)",
                root, rendering.HEIGHT, rendering.WIDTH)
    return rendering.HEIGHT, rendering.WIDTH
