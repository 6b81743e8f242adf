"""Record scripted demonstrations in the simulator into ACT-layout HDF5 files, resumably.

Episode files are `episode_0000.hdf5`, `episode_0001.hdf5`, ... in the output folder, each written
atomically. Seeds are used in order from `seed`: episode i gets seed + i until an expert fails;
a failed seed is counted (and listed in `collect.json`), nothing is saved, and the next seed is tried.
Running the same collection again skips the files already there and goes on with the next unused
seed, so an interrupted collection resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path
from typing import Any

import h5py
from tqdm.auto import tqdm

from vidar import rendering
from vidar.atomic import atomic_path, write_json
from vidar.errors import ConfigError, DataError

log = logging.getLogger(__name__)

SUMMARY = "collect.json"
EPISODE = "episode_{:04d}.hdf5"
_EPISODE_RE = re.compile(r"^episode_(\d+)\.hdf5$")
SETTINGS = ("task", "split", "height", "width", "frame_stride", "instruction")


def episode_path(out: Path, index: int) -> Path:
    """Where episode `index` lives."""
    return out / EPISODE.format(index)


def existing_episodes(out: Path) -> dict[int, Path]:
    """Finished episode files in `out` by index (temp files of an interrupted write are not episodes)."""
    if not out.is_dir():
        return {}
    found = {}
    for path in out.iterdir():
        match = _EPISODE_RE.match(path.name)
        if match:
            found[int(match.group(1))] = path
    return found


def generate_source(root: str | Path, **settings: Any) -> dict[str, Any]:
    """The `sim` episode generator (`data.generate.kind: sim`, entry point `vidar.generators`): collect the
    source's missing expert episodes into `root`; `settings` are `collect_episodes`'s."""
    return collect_episodes(out=root, **settings)


def collect_episodes(
    task: str,
    out: str | Path,
    episodes: int = 50,
    split: str = "clean",
    seed: int = 0,
    height: int = rendering.HEIGHT,
    width: int = rendering.WIDTH,
    frame_stride: int = rendering.FRAME_STRIDE,
    instruction: str | None = None,
    max_attempts: int = 10,
    progress: bool = True,
) -> dict[str, Any]:
    """Record `episodes` successful expert episodes of `task` into `out`; returns the `collect.json` summary.

    Frames are rendered at `height` x `width` per camera and stored every `frame_stride`-th simulator
    step (50/frame_stride Hz; qpos and action at the same steps). `instruction` None uses the task's
    default text. `max_attempts` is how many seeds in a row may fail before collection stops with an
    error (the finished episodes stay).
    """
    from vidar.sim.env import FPS, TASKS
    from vidar.sim.experts import record_expert_episode
    from vidar.sim.scene import SPLITS

    if task not in TASKS:
        raise ConfigError(f"unknown task '{task}'; choose one of: {', '.join(TASKS)}")
    if split not in SPLITS:
        raise ConfigError(f"unknown split '{split}'; choose one of: {', '.join(SPLITS)}")
    for key, value in (("episodes", episodes), ("frame_stride", frame_stride), ("max_attempts", max_attempts),
                       ("height", height), ("width", width)):
        if int(value) < 1:
            raise ConfigError(f"{key} must be a positive integer, got {value}")
    out = Path(out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    text = instruction or TASKS[task]
    settings = {"task": task, "split": split, "height": int(height), "width": int(width),
                "frame_stride": int(frame_stride), "instruction": text}
    state = _load_state(out, settings)
    for stale in out.glob(".episode_*"):  # temp files of a write that was killed
        stale.unlink(missing_ok=True)
    done = existing_episodes(out)
    seeds: dict[int, int] = {int(i): int(s) for i, s in state["seeds"].items() if int(i) in done}
    for index, path in done.items():
        if index not in seeds:
            seeds[index] = _file_seed(path)
    failed: list[int] = list(state["failed_seeds"])
    tried = [*seeds.values(), *failed]
    next_seed = max(int(seed), max(tried) + 1) if tried else int(seed)
    todo = [i for i in range(int(episodes)) if i not in done]

    start = time.perf_counter()
    frames_written, steps_simulated = 0, 0

    def summary(finished: bool) -> dict[str, Any]:
        wall = time.perf_counter() - start
        run = {"wall_time_s": round(wall, 3), "episodes_written": len(seeds) - len(done),
               "frames_per_second": round(frames_written / max(wall, 1e-9), 2),
               "sim_steps_per_second": round(steps_simulated / max(wall, 1e-9), 2)}
        return {
            **settings,
            "episodes": len(seeds),
            "requested": int(episodes),
            "complete": finished,
            "first_seed": int(state.get("first_seed", seed)),
            "seeds": {str(i): seeds[i] for i in sorted(seeds)},
            "failed_seeds": failed,
            "failures": len(failed),
            "fps": float(FPS) / int(frame_stride),
            "wall_time_s": round(float(state.get("wall_time_s", 0.0)) + wall, 3),
            "frames_per_second": run["frames_per_second"],
            "runs": [*state.get("runs", []), *([run] if todo else [])],  # a call with nothing to collect is no run
        }

    bar = tqdm(total=int(episodes), initial=int(episodes) - len(todo), desc=f"collect {task}", unit="ep",
               disable=not progress, dynamic_ncols=True)
    try:
        for index in todo:
            streak = 0
            while True:
                trial = next_seed
                next_seed += 1
                episode, success = record_expert_episode(task, trial, split=split, height=height, width=width,
                                                         frame_stride=frame_stride, instruction=text)
                steps_simulated += episode.num_steps * int(frame_stride)
                if success:
                    break
                failed.append(trial)
                streak += 1
                bar.set_postfix(failures=len(failed))
                log.info("expert failed on %s seed %d; trying seed %d", task, trial, next_seed)
                if streak >= int(max_attempts):
                    write_json(out / SUMMARY, summary(False))
                    raise DataError(
                        f"the {task} expert failed on {streak} seeds in a row ({trial - streak + 1}..{trial}, "
                        f"split {split}); raise max_attempts or check the scene; {len(seeds)} episodes are in {out}"
                    )
            _write_episode(episode_path(out, index), episode, {"seed": trial, "task": task, "split": split,
                                                              "frame_stride": int(frame_stride)})
            seeds[index] = trial
            frames_written += episode.num_steps
            write_json(out / SUMMARY, summary(False))
            bar.update(1)
    finally:
        bar.close()
    result = summary(True)
    write_json(out / SUMMARY, result)
    return result


def _load_state(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """The previous run's summary, refusing to mix episodes made with other settings into one folder."""
    path = out / SUMMARY
    empty = {"seeds": {}, "failed_seeds": [], "wall_time_s": 0.0, "runs": []}
    if not path.is_file():
        return empty
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path} is not readable JSON ({exc}); delete it to rebuild it from the episode files") \
            from exc
    changed = [f"{k}={state.get(k)!r} (now {settings[k]!r})" for k in SETTINGS if state.get(k) != settings[k]]
    if changed:
        if existing_episodes(out):
            raise ConfigError(f"{out} holds episodes collected with other settings: {', '.join(changed)}; "
                              "use another out= folder or the same settings")
        return empty
    return {**empty, **state}


def _file_seed(path: Path) -> int:
    """The seed stored in an episode file's `seed` attribute."""
    try:
        with h5py.File(path, "r") as f:
            return int(f.attrs["seed"])
    except (OSError, KeyError) as exc:
        raise DataError(f"{path}: no readable `seed` attribute ({exc}); it was not written by "
                        "`python -m vidar collect`, move it out of this folder") from exc


def _write_episode(path: Path, episode: Any, attrs: dict[str, Any]) -> Path:
    """vidar's HDF5 layout plus collection attributes, appearing atomically under `path`."""
    from vidar.data.hdf5 import write_episode

    with atomic_path(path) as tmp:
        write_episode(tmp, episode)
        with h5py.File(tmp, "r+") as f:
            for key, value in attrs.items():
                f.attrs[key] = value
    return path
