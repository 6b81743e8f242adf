"""`hold`: a policy that keeps both arms where they are (a baseline, and the template for your own policy)."""

from __future__ import annotations

import numpy as np

from vidar.policies import EpisodeContext


class HoldPolicy:
    """Repeats the observed joint positions for `chunk` steps: the success rate of doing nothing."""

    def __init__(self, chunk: int = 50) -> None:
        self.chunk = int(chunk)

    def reset(self, context: EpisodeContext) -> None:
        """Nothing to prepare."""

    def act(self, observation, instruction: str) -> np.ndarray:
        """The current joint positions, `chunk` times."""
        return np.repeat(np.asarray(observation.qpos, dtype=np.float32)[None], self.chunk, axis=0)


def build(node) -> HoldPolicy:
    """policy=hold (a factory takes the policy's Hydra node)."""
    return HoldPolicy(chunk=node.get("chunk", 50))
