"""`scripted`: ACT's scripted expert for the episode's task and seed (vidar.sim.experts), executed open-loop."""

from __future__ import annotations

import numpy as np
from omegaconf import DictConfig

from vidar.policies.base import ChunkedPlan, Policy
from vidar.protocol import EpisodeContext, Observation


class ScriptedPolicy:
    """The expert's joint trajectory for this scene, `chunk` steps per act()."""

    def __init__(self, chunk: int | None = 100) -> None:
        self._plan = ChunkedPlan(chunk)

    def reset(self, context: EpisodeContext) -> None:
        """Plan the expert's joint trajectory for this scene."""
        from vidar.sim.experts import expert_joint_trajectory

        self._plan.start(expert_joint_trajectory(context.task, context.seed))

    @property
    def chunk_steps(self) -> int | None:
        """Steps per act() (None: the whole trajectory at once)."""
        return self._plan.chunk

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next `chunk` steps of the expert's trajectory."""
        return self._plan.next_chunk()


def build(node: DictConfig) -> Policy:
    """policy=scripted."""
    return ScriptedPolicy(chunk=node.get("chunk", 100))
