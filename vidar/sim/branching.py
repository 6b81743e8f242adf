"""Trying several action chunks from one simulator state: what executing each would have reached.

`try_branches` executes each chunk from the state the simulator is in, without rendering (but the last frame
when asked), records what each reached and goes back to the state it started from, so the caller's rollout
continues as if nothing had been tried. It is the ground truth a reranker's choice can be judged against:
the branch a perfect reranker would keep, for the outcome the simulation actually gives.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Branch:
    """What executing one chunk from the shared state reached."""

    reward: int                 # the reward stage after the chunk's last step
    chunk_best: int             # the highest reward stage during the chunk's steps (0 for none)
    episode_best: int           # the episode's highest stage once the chunk has run (earlier steps included)
    success: bool               # the episode has reached the top stage
    steps: int                  # steps executed (fewer than the chunk's when the episode's max_steps came first)
    images: dict[str, np.ndarray] | None = None  # the cameras after the last step, when rendered


def try_branches(env, chunks: Sequence[np.ndarray], render_end: bool = False) -> list[Branch]:
    """Execute every chunk [steps, action_dim] from the simulator's current state; the state is unchanged after.

    `env` is an `AlohaSim` (anything with `snapshot`, `restore`, `step`, `render` and its reward properties).
    A chunk is cut at the episode's `max_steps`, as an evaluation cuts it. `render_end` renders the cameras
    after each branch's last step (`Branch.images`)."""
    start = env.snapshot()
    branches = []
    try:
        for chunk in chunks:
            env.restore(start)
            best, steps = 0, 0
            for action in chunk:
                if env.done:
                    break
                env.step(action, render=False)
                steps += 1
                best = max(best, env.reward)
            images = env.render() if render_end else None
            branches.append(Branch(env.reward, best, env.max_reward_reached, env.success, steps, images))
    finally:
        env.restore(start)
    return branches
