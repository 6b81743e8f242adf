"""Converting episodes between ACT's HDF5 layout and LeRobot's dataset format, both ways.

HDF5 -> LeRobot v3.0: cameras keep their names (`top` -> `observation.images.top`), qpos / qvel / action
become `observation.state` / `observation.velocity` (only when recorded) / `action`, the instruction the
task, the file's fps the dataset's, the embodiment's robot and joint names `robot_type` and `names`.
LeRobot (v2.0 / v2.1 / v3.0) -> HDF5: the reverse, one `episode_<index>.hdf5` per episode under the
dataset's own index, the embodiment recorded with its robot and joint names, `sim` false (a LeRobot
dataset records no simulator flag, and ACT's loader treats the two differently).
Frames travel in parts of `part_steps` steps, so full-size episodes never sit in memory whole. The
output is built in a temporary folder beside `out` and renamed into place when complete: a failed or
interrupted conversion leaves nothing behind, and an existing folder is never written into.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vidar.atomic import plain_dir_mode, write_json
from vidar.data.episode import Episode
from vidar.data.episode_ref import EpisodeRef
from vidar.data.formats import detect_format, open_episodes
from vidar.errors import ConfigError, DataError

log = logging.getLogger(__name__)

TARGETS = ("lerobot", "hdf5")


def convert(
    src: str | Path,
    out: str | Path,
    to: str | None = None,
    instruction: str | None = None,
    embodiment: str | None = None,
    fps: float | None = None,
    codec: str = "libsvtav1",
    crf: int | None = 30,
    gop: int = 2,
    chunks_size: int = 1000,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
    part_steps: int = 64,
) -> dict[str, Any]:
    """Convert the episodes in `src` into a new folder `out`, in the other format (or `to`); a summary dict."""
    src, out = Path(src).expanduser(), Path(out).expanduser()
    source = detect_format(src)
    target = to or ("lerobot" if source == "hdf5" else "hdf5")
    if target not in TARGETS:
        raise ConfigError(f"to={target!r} is not one of {', '.join(TARGETS)}")
    if target == source:
        raise ConfigError(f"{src} already is a {source} dataset; convert writes the other format (to=lerobot|hdf5)")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"out={out} already exists and is not empty; convert never writes into existing data, "
                          "choose a new folder")
    if part_steps < 1:
        raise ConfigError(f"part_steps must be >= 1, got {part_steps}")
    episodes = open_episodes(src, source, embodiment=embodiment)
    if not episodes:
        raise DataError(f"{src} holds no episodes to convert")
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    try:
        if target == "lerobot":
            steps = _to_lerobot(episodes, work, instruction, embodiment, fps, part_steps, codec=codec, crf=crf,
                                gop=gop, chunks_size=chunks_size, data_files_size_in_mb=data_files_size_in_mb,
                                video_files_size_in_mb=video_files_size_in_mb)
        else:
            steps = _to_hdf5(episodes, work, instruction, embodiment, part_steps)
        os.chmod(work, plain_dir_mode())  # a lab's group can read the new dataset as any folder it makes
        if out.exists():
            out.rmdir()  # empty, checked above
        work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return {"src": str(src), "from": source, "out": str(out), "to": target, "episodes": len(episodes), "steps": steps}


def _parts(episode: EpisodeRef, keys: list[str], part_steps: int) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
    """(steps, {camera: frames}) of an episode, `part_steps` consecutive steps at a time."""
    length = episode.meta()["num_steps"]
    for start in range(0, length, part_steps):
        steps = np.arange(start, min(start + part_steps, length))
        yield steps, episode.read_views(keys, steps)


def _instruction(episode: EpisodeRef, fallback: str | None) -> str:
    text = episode.meta()["instruction"] if episode.meta()["instruction"] is not None else fallback
    if text is None:
        raise DataError(f"{episode.label}: records no instruction (ACT's recorder writes none); pass instruction=TEXT")
    return text


def _to_lerobot(episodes: list[EpisodeRef], work: Path, instruction: str | None, embodiment: str | None,
                fps: float | None, part_steps: int, **settings: Any) -> int:
    """HDF5 episodes -> a LeRobot v3.0 dataset: the robot type and joint names of the episodes' embodiment,
    velocities only when the files record them, and `meta/source_episodes.json` mapping each new episode
    index to its source file (LeRobot numbers episodes 0..N-1)."""
    from vidar.data.lerobot.layout import IMAGE_PREFIX
    from vidar.data.lerobot.writer import LeRobotWriter

    first = episodes[0].meta()
    shapes = {key: tuple(shape[1:3]) for key, shape in first["image_shapes"].items()}
    rate = first["fps"] if first["fps_from_file"] or fps is None else float(fps)
    spec = episodes[0].embodiment(embodiment)
    if first.get("action_dim") is None:
        raise DataError(f"{episodes[0].label}: stores no actions; a LeRobot dataset needs `action` per step")
    velocity = episodes[0].read_signals(slice(0, 1))[2] is not None
    writer = LeRobotWriter(work, rate, {IMAGE_PREFIX + key: shape for key, shape in shapes.items()},
                           list(spec.action_names), robot_type=spec.robot.replace(" ", "_"), velocity=velocity,
                           state_names=None if spec.state_names is None else list(spec.state_names), **settings)
    steps, sources = 0, []
    for episode in episodes:
        meta = episode.meta()
        own = {key: tuple(shape[1:3]) for key, shape in meta["image_shapes"].items()}
        if own != shapes or meta["fps"] != first["fps"]:
            raise DataError(f"{episode.label}: cameras {own} at {meta['fps']:g} fps, but the first episode has "
                            f"{shapes} at {first['fps']:g} fps; a LeRobot dataset holds one camera layout and rate")
        qpos, action, qvel = episode.read_signals(slice(None))
        parts = ({IMAGE_PREFIX + key: frames for key, frames in views.items()}
                 for _, views in _parts(episode, list(shapes), part_steps))
        try:
            index = writer.add_episode(_instruction(episode, instruction), qpos, action, qvel if velocity else None,
                                       parts)
        except DataError as e:
            raise DataError(f"{episode.label}: {e}") from None
        sources.append({"episode_index": index, "source": episode.label})
        steps += meta["num_steps"]
        log.info("converted %s (%d steps)", episode.label, meta["num_steps"])
    writer.finish()
    write_json(work / SOURCE_EPISODES, {"episodes": sources})
    return steps


SOURCE_EPISODES = "meta/source_episodes.json"
"""Which source file each episode of a converted LeRobot dataset came from."""


def _to_hdf5(episodes: list[EpisodeRef], work: Path, instruction: str | None, embodiment: str | None,
             part_steps: int) -> int:
    """LeRobot episodes -> one `episode_<index>.hdf5` each, named by the dataset's own episode index, with the
    embodiment (robot, joint names, cameras) and `sim` of the source (real data is not marked simulated)."""
    from vidar.data.hdf5 import write_episode_parts

    steps = 0
    for position, episode in enumerate(episodes):
        index = getattr(getattr(episode, "entry", None), "index", position)
        text = _instruction(episode, instruction)
        try:
            write_episode_parts(work / f"episode_{index}.hdf5", _episode_parts(episode, text, embodiment, part_steps),
                                label=episode.label)
        except DataError as e:
            raise DataError(f"{episode.label}: {str(e).split(': ', 1)[-1]}") from None
        steps += episode.meta()["num_steps"]
        log.info("converted %s (%d steps)", episode.label, episode.meta()["num_steps"])
    return steps


def _episode_parts(episode: EpisodeRef, text: str, embodiment: str | None, part_steps: int) -> Iterator[Episode]:
    """The episode as consecutive Episodes of `part_steps` steps, cameras named without LeRobot's prefix."""
    from vidar.data.lerobot.layout import IMAGE_PREFIX

    meta = episode.meta()
    spec = episode.embodiment(embodiment)
    qpos, action, qvel = episode.read_signals(slice(None))
    for rows, views in _parts(episode, list(meta["cameras"]), part_steps):
        yield Episode(
            views={key.removeprefix(IMAGE_PREFIX): frames for key, frames in views.items()},
            qpos=None if qpos is None else qpos[rows], action=None if action is None else action[rows],
            instruction=text, embodiment=spec.name, fps=meta["fps"],
            qvel=None if qvel is None else qvel[rows], sim=bool(meta.get("sim")), spec=spec,
        )
