"""Episodes on disk in any supported format, behind one interface.

`open_episodes(root, format)` lists a folder's episodes as `EpisodeRef`s: ACT's HDF5 files (`hdf5`,
`vidar.data.hdf5`) or a LeRobot dataset of codebase v2.0/v2.1/v3.0 (`lerobot`, `vidar.data.lerobot`);
`auto` tells them apart by what is in the folder. A ref is small and picklable (DataLoader workers
get copies) and reads only the steps asked for, so datasets, conversion and the policy treat every
format alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vidar.data.episode_ref import SIGNAL_KEYS, EpisodeRef, SourceOptions
from vidar.data.hdf5 import Hdf5Episode, list_episodes
from vidar.data.lerobot import LeRobotFolder
from vidar.embodiment import EmbodimentSpec, get_embodiment
from vidar.errors import ConfigError, DataError

FORMATS = ("auto", "hdf5", "lerobot")
"""Values of data.format (and of a source's `format`)."""

LEROBOT_INFO = "meta/info.json"


def detect_format(root: str | Path) -> str:
    """`lerobot` for a folder with meta/info.json, `hdf5` for one with *.hdf5 episodes; DataError otherwise."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"data folder {root} does not exist or is not a folder; collect demonstrations with "
                        f"`python -m vidar collect out={root}` or set data.root")
    if (root / LEROBOT_INFO).is_file():
        return "lerobot"
    if any(root.glob("*.hdf5")):
        return "hdf5"
    raise DataError(
        f"data folder {root} holds no episodes: no ACT HDF5 files (*.hdf5) and no LeRobot dataset ({LEROBOT_INFO}); "
        f"collect demonstrations with `python -m vidar collect out={root}` or point data.root at a dataset"
    )


def open_episodes(
    root: str | Path,
    format: str = "auto",
    cameras: Mapping[str, Any] | None = None,
    episodes: Sequence[int] | None = None,
    embodiment: str | EmbodimentSpec | None = None,
    robot: str | None = None,
    keys: Mapping[str, str | None] | None = None,
) -> list[EpisodeRef]:
    """The episodes of the dataset in `root` (only the indices `episodes` when given), in order.

    `cameras` ({view: stored key, [keys] or {key, role}}) says which stored camera feeds each view of the
    embodiment; by default a view is fed by the camera named like it or one of its aliases. `embodiment`
    (a name or spec; None / `auto`: the data's own), `robot` and `keys` are the source's (`SourceOptions`).
    Only the selected episodes' files are checked and read.
    """
    if format not in FORMATS:
        raise ConfigError(f"data format {format!r} is not one of {', '.join(FORMATS)}; set data.format "
                          "(or the source's `format`)")
    options = SourceOptions(cameras, embodiment, robot, _signal_keys(keys))
    if options.explicit is not None:
        get_embodiment(options.explicit)  # an unknown name fails before any file is read
    kind = detect_format(root) if format == "auto" else format
    if kind == "lerobot":
        refs = LeRobotFolder(root, options.keys).episodes(episodes, options)
        if refs:
            refs[0].embodiment()  # a camera map or embodiment that does not fit the data fails here
        return refs
    if options.keys:
        raise ConfigError(f"{root}: `keys` maps LeRobot feature names; ACT HDF5 files keep /observations/qpos and "
                          "/action (drop the source's `keys`)")
    files = list_episodes(root)
    return [Hdf5Episode(files[i], options) for i in _positions(root, episodes, len(files))]


def _signal_keys(keys: Mapping[str, str | None] | None) -> dict[str, str | None] | None:
    """A source's `keys` node ({state: KEY, action: KEY}, null: not stored), checked."""
    if keys is None:
        return None
    if not isinstance(keys, Mapping) or set(keys) - set(SIGNAL_KEYS):
        raise ConfigError(f"a source's `keys` maps {' and '.join(SIGNAL_KEYS)} to stored feature names (null: the "
                          f"data has none), e.g. {{state: state, action: actions}}; got {keys!r}")
    return {k: (None if v is None else str(v)) for k, v in keys.items()}


def _positions(root: str | Path, episodes: Sequence[int] | None, count: int) -> list[int]:
    """Indices `episodes` (all when None) of a folder holding `count` episode files, checked."""
    if episodes is None:
        return list(range(count))
    bad = [i for i in episodes if not isinstance(i, (int, np.integer)) or not 0 <= i < count]
    if bad:
        raise DataError(f"episode indices {bad} are out of range: {root} holds {count} episode files "
                        f"(0-{count - 1} in natural file order); fix data.episodes (or the source's `episodes`)")
    return [int(i) for i in episodes]


def as_episode(item: EpisodeRef | str | Path) -> EpisodeRef:
    """An EpisodeRef as it is; a path as the HDF5 episode file it names."""
    if isinstance(item, EpisodeRef):
        return item
    return Hdf5Episode(Path(item))
