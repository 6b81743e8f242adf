"""Roll a policy out in the MuJoCo ALOHA simulator on fixed seeds: success, reward stages, videos.

Episode k runs on scene seed `seed + k`. The default first seed (100000) keeps evaluation scenes
apart from collection seeds (0, 1, ...), so a policy is never judged on its training scenes.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from vidar import rendering
from vidar.atomic import write_json
from vidar.embodiment import ALOHA, is_simulator
from vidar.errors import ConfigError, VidarError
from vidar.protocol import EpisodeContext, Policy, check_chunk, embodiment_of

log = logging.getLogger(__name__)

EVAL_SEED = 100_000
VIDEO_VIEWS = ("all", "top")


def check_task_split(task: str, split: str) -> None:
    """Raise ConfigError (one line, listing the choices) for an unknown task or split."""
    from vidar.sim.env import TASKS
    from vidar.sim.scene import SPLITS

    if task not in TASKS:
        raise ConfigError(f"unknown task '{task}'; choose one of: {', '.join(TASKS)}")
    if split not in SPLITS:
        raise ConfigError(f"unknown split '{split}'; choose one of: {', '.join(SPLITS)}")


def evaluate_policy(
    policy: Policy,
    task: str,
    split: str = "clean",
    episodes: int = 10,
    seed: int = EVAL_SEED,
    out_dir: str | Path | None = None,
    camera_height: int = rendering.HEIGHT,
    camera_width: int = rendering.WIDTH,
    max_steps: int = 400,
    video_episodes: int = 2,
    video_stride: int = 2,
    video_view: str = "all",
    instruction: str | None = None,
    stop_on_success: bool = False,
    progress: bool = True,
    policy_name: str | None = None,
) -> dict[str, Any]:
    """Run `episodes` rollouts of `policy` and return (and write to out_dir/results.json) the results.

    `camera_height` x `camera_width` is the size of each rendered camera (the training episodes' size). The first `video_episodes` rollouts are
    written as mp4 (`out_dir/videos/`), one frame every `video_stride` simulator steps, showing all
    three views aggregated (`video_view="all"`) or the top camera (`"top"`); when the policy has
    `imagined_frames()`, its imagined frames are placed beside the executed ones. `stop_on_success`
    ends an episode as soon as the top reward stage is reached.

    With `out_dir`, each episode is appended to `out_dir/episodes.jsonl` as it ends and results.json rebuilt,
    so a rerun of the same evaluation into the same folder runs only the episodes not finished yet. An
    episode that raises is recorded in `errors` and the others go on; a VidarError (a bad config, a plugin
    breaking its contract) would fail every episode alike and stops the evaluation at once.
    """
    from vidar.sim.env import TASKS, AlohaSim
    from vidar.video.io import write_mp4

    check_task_split(task, split)
    spec = embodiment_of(policy)
    if not is_simulator(spec):
        raise ConfigError(f"policy {policy_name or type(policy).__name__} acts for embodiment {spec.name!r} "
                          f"({spec.action_dim} actions: {', '.join(spec.action_names[:3])}, ...), which the ALOHA "
                          f"simulator does not run; evaluate it on its own robot (`vidar serve`), or evaluate a run "
                          f"trained on the simulator's {ALOHA.name!r} episodes")
    if int(episodes) < 1:
        raise ConfigError(f"episodes must be a positive integer, got {episodes}")
    if video_view not in VIDEO_VIEWS:
        raise ConfigError(f"unknown video_view '{video_view}'; choose one of: {', '.join(VIDEO_VIEWS)}")
    if int(video_stride) < 1:
        raise ConfigError(f"video_stride must be a positive integer, got {video_stride}")
    out = Path(out_dir) if out_dir is not None else None
    instruction = instruction or TASKS[task]
    name = policy_name or type(policy).__name__
    env = AlohaSim(task, split=split, height=camera_height, width=camera_width, max_steps=max_steps)
    seeds = [int(seed) + k for k in range(int(episodes))]
    settings = {"policy": name, "task": task, "split": split, "instruction": instruction, "max_steps": int(max_steps),
                "camera": [int(camera_height), int(camera_width)], "stop_on_success": bool(stop_on_success)}
    journal = out / EPISODES if out is not None else None
    finished = read_journal(journal, settings) if journal is not None else {}
    start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    errors: list[dict[str, Any]] = []
    resumed = 0
    bar = tqdm(seeds, desc=f"eval {task}/{split}", unit="ep", disable=not progress, dynamic_ncols=True)
    try:
        for k, episode_seed in enumerate(bar):
            if episode_seed in finished:  # a rerun of the same evaluation: this episode is done
                rows.append(finished[episode_seed])
                resumed += 1
                continue
            record = out is not None and k < int(video_episodes)
            context = EpisodeContext(task, episode_seed, split, instruction)
            inner = tqdm(total=int(max_steps), desc=f"  episode {k} (seed {episode_seed})", unit="step", leave=False,
                         disable=not progress, dynamic_ncols=True)

            def shown(chunks: int, steps: int, seconds: float, inner: tqdm = inner) -> None:
                inner.update(steps - inner.n)
                inner.set_postfix(plans=chunks, last_plan=f"{seconds:.1f}s")

            try:
                row = run_episode(env, policy, context, instruction, max_steps=int(max_steps), record=record,
                                  video_stride=int(video_stride), stop_on_success=stop_on_success, source=name,
                                  on_chunk=shown)
            except VidarError:  # a bad config or a plugin breaking its contract fails every episode alike: stop
                raise
            except Exception as error:  # noqa: BLE001 - recorded with its error; the other episodes go on
                log.exception("%s: episode %d (seed %d) failed", name, k, episode_seed)
                errors.append({"seed": episode_seed, "error": f"{type(error).__name__}: {error}"})
                if journal is not None:
                    append_journal(journal, {"settings": settings, **errors[-1]})
                continue
            finally:
                inner.close()
            frames, imagined, extra = row.pop("frames"), row.pop("imagined"), row.pop("extra_videos")
            if record and frames:
                video = out / "videos" / f"episode_{k:03d}_seed{episode_seed}.mp4"
                row["video"] = str(write_rollout_video(video, frames, imagined, video_view,
                                                       fps=env_fps() / int(video_stride)))
                for extra_name, (extra_frames, extra_fps) in extra.items():
                    path = out / "videos" / f"episode_{k:03d}_seed{episode_seed}_{extra_name}.mp4"
                    row.setdefault("extra_videos", {})[extra_name] = str(write_mp4(path, extra_frames, extra_fps))
            rows.append(row)
            if journal is not None:  # written as it ends: a later error or kill loses nothing finished
                append_journal(journal, {"settings": settings, **row})
                write_json(out / "results.json", summarise(rows, errors, seeds, settings, start, resumed))
            bar.set_postfix(success=f"{sum(r['success'] for r in rows)}/{len(rows)}")
    finally:
        bar.close()
        env.close()
    results = summarise(rows, errors, seeds, settings, start, resumed)
    if out is not None:
        write_json(out / "results.json", results)
    return results


EPISODES = "episodes.jsonl"
"""One line per finished (or failed) episode of an evaluation, appended as each ends; results.json is built from it."""


def summarise(rows: list[dict[str, Any]], errors: list[dict[str, Any]], seeds: list[int], settings: dict[str, Any],
              start: float, resumed: int = 0) -> dict[str, Any]:
    """results.json: success and reward-stage rates over the finished episodes, every episode, the failed ones."""
    wall = time.perf_counter() - start
    max_rewards = [r["max_reward"] for r in rows]
    from vidar.sim.env import MAX_REWARD

    return {
        "policy": settings["policy"],
        "task": settings["task"],
        "split": settings["split"],
        "instruction": settings["instruction"],
        "episodes": len(rows),
        "seeds": seeds,
        "success_rate": float(np.mean([r["success"] for r in rows])) if rows else float("nan"),
        "stage_rates": {str(s): float(np.mean([m >= s for m in max_rewards])) if rows else float("nan")
                        for s in range(1, MAX_REWARD + 1)},
        "max_rewards": max_rewards,
        "clipped_steps": [r["clipped_steps"] for r in rows],
        "clipped_arm_steps": [r.get("clipped_arm_steps") for r in rows],  # null: journalled before it was counted
        "per_episode": rows,
        "errors": errors,
        "fallbacks": sum(int((r.get("policy") or {}).get("fallbacks", 0)) for r in rows),
        "resumed_episodes": resumed,
        "camera_height": settings["camera"][0],
        "camera_width": settings["camera"][1],
        "max_steps": settings["max_steps"],
        "wall_time_s": round(wall, 3),
        "steps_per_second": round(sum(r["steps"] for r in rows) / max(wall, 1e-9), 2),
        "videos": [r["video"] for r in rows if "video" in r],
    }


def read_journal(path: Path, settings: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The finished episodes of an earlier run of the same evaluation, by seed (failed ones are tried again).

    A journal of another evaluation (policy, task, split, instruction, steps, camera size) is a ConfigError:
    its episodes are not this one's. A torn last line (a killed run) is skipped.
    """
    if not path.is_file():
        return {}
    finished: dict[int, dict[str, Any]] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s:%d: not a whole line (a killed run); that episode runs again", path, number)
            continue
        if entry.get("settings") != settings:
            raise ConfigError(f"{path} holds episodes of another evaluation ({entry.get('settings')}), not of "
                              f"{settings}; choose another output folder (hydra.run.dir) or remove it")
        if "error" not in entry:
            entry.pop("settings")
            finished[int(entry["seed"])] = entry
    if finished:
        log.info("%s: %d finished episodes of an earlier run are kept", path, len(finished))
    return finished


def append_journal(path: Path, entry: dict[str, Any]) -> None:
    """Add one line to the journal and make it durable before going on."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(entry, default=str) + "\n")
        f.flush()
        os.fsync(f.fileno())


def env_fps() -> float:
    """The simulator's control rate (Hz)."""
    from vidar.sim.env import FPS

    return float(FPS)


def run_episode(
    env: Any,
    policy: Policy,
    context: EpisodeContext,
    instruction: str,
    max_steps: int,
    record: bool = False,
    video_stride: int = 2,
    stop_on_success: bool = False,
    source: str = "policy",
    on_chunk: Callable[[int, int, float], None] | None = None,
) -> dict[str, Any]:
    """One rollout: reset, then chunks from `policy.act` executed open-loop until max_steps (or success).

    `on_chunk(chunks, steps, seconds)` is told after each executed chunk how many chunks (plans) and steps the
    episode has had and how long the last `act` took (the evaluation's progress display).

    Cameras are rendered only where they are needed: the observation a chunk ends on (what the policy
    sees next) and, when recording, every `video_stride`-th step.
    """
    start = time.perf_counter()
    observation = env.reset(context.seed, render=True)
    policy.reset(context)
    frames: list[tuple[int, dict[str, np.ndarray]]] = [(0, _copy(observation.images))] if record else []
    steps, done = 0, False
    chunks = 0
    while not done and steps < max_steps:
        asked = time.perf_counter()
        chunk = check_chunk(policy.act(observation, instruction), ALOHA.action_dim, source)
        acted = time.perf_counter() - asked
        chunks += 1
        if len(chunk) == 0:
            break
        for i, action in enumerate(chunk):
            steps += 1
            last = i == len(chunk) - 1 or steps >= max_steps
            video = record and steps % video_stride == 0
            observation = env.step(action, render=last or video)
            if video:
                frames.append((steps, _copy(observation.images)))
            if (stop_on_success and env.success) or steps >= max_steps:
                done = True
                break
        if on_chunk is not None:
            on_chunk(chunks, steps, acted)
    imagined, extra = None, {}
    if record and callable(getattr(policy, "imagined_frames", None)):
        imagined = policy.imagined_frames()
    if record and callable(getattr(policy, "extra_videos", None)):
        extra = policy.extra_videos()
    info = policy.episode_info() if callable(getattr(policy, "episode_info", None)) else None
    return {
        "seed": context.seed,
        "max_reward": int(env.max_reward_reached),
        "success": bool(env.success),
        "steps": steps,
        "clipped_steps": int(env.clipped_steps),
        "clipped_arm_steps": int(env.clipped_arm_steps),
        "wall_time_s": round(time.perf_counter() - start, 3),
        **({"policy": info} if info else {}),
        "frames": frames,
        "imagined": imagined,
        "extra_videos": extra,
    }


def _copy(images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {name: np.array(image, dtype=np.uint8, copy=True) for name, image in images.items()}


def rollout_frames(frames: Sequence[tuple[int, dict[str, np.ndarray]]], view: str) -> np.ndarray:
    """Executed frames uint8 [N, H', W', 3]: the three views aggregated (H' = 3H/2) or the top camera."""
    from vidar.embodiment import get_embodiment
    from vidar.data.observation import aggregate

    if view == "top":
        return np.stack([images["top"] for _, images in frames])
    spec = get_embodiment("aloha")
    h, w = next(iter(frames[0][1].values())).shape[:2]
    height, width = 3 * h // 2 // 3 * 3, w // 2 * 2
    return np.stack([aggregate(images, spec, height, width) for _, images in frames])


def write_rollout_video(
    path: Path,
    frames: Sequence[tuple[int, dict[str, np.ndarray]]],
    imagined: np.ndarray | None,
    view: str,
    fps: float,
) -> Path:
    """An mp4 of the executed frames, with the policy's imagined frame of the same step on the right."""
    from vidar.data.observation import resize
    from vidar.video.io import write_mp4

    executed = rollout_frames(frames, view)
    if imagined is not None and len(imagined):
        imagined = np.asarray(imagined, dtype=np.uint8)
        steps = np.minimum([step for step, _ in frames], len(imagined) - 1)
        h = executed.shape[1]
        w = max(2, round(imagined.shape[2] * h / imagined.shape[1]))
        beside = resize(imagined[steps], h, w)
        gap = np.full((*executed.shape[:2], 2, 3), 255, dtype=np.uint8)
        executed = np.concatenate([executed, gap, beside], axis=2)
    return write_mp4(path, executed, fps)


