"""The policy protocol's data types, embodiment-neutral: what the simulator, the policies and the server share.

An `Observation` is one step as a robot sees it (joint positions, camera images); `EpisodeContext` is what a
policy is told at the start of an episode; `Policy` is what every policy provides (`vidar.policies.base` says
the rest of the contract); `check_chunk` holds a policy's action chunk to its embodiment's
action size. Nothing here imports the simulator, a policy or the server, so each of them can import it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vidar.embodiment import ALOHA, EmbodimentSpec
from vidar.errors import DataError

CONTROL_HZ = ALOHA.control_hz
"""The ALOHA simulator's control rate (its spec's); other embodiments carry their own (`control_hz`)."""


@dataclass
class Observation:
    """One step: qpos [state_dim] float32, qvel (or zeros), images {camera: uint8 [H,W,3]} if rendered."""

    qpos: np.ndarray
    qvel: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    reward: int = 0
    step: int = 0


@dataclass(frozen=True)
class EpisodeContext:
    """What a policy is told at the start of an episode."""

    task: str
    seed: int
    split: str = "clean"
    instruction: str = ""


@runtime_checkable
class Policy(Protocol):
    """Anything with `reset` and `act` (optional hooks: `vidar.policies.base`)."""

    def reset(self, context: EpisodeContext) -> None:
        """Start a new episode (scene seed, split, task and instruction in `context`)."""

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next chunk of actions, float [n, action_dim] of its embodiment, executed open-loop; n = 0 ends
        the episode."""


def embodiment_of(policy: Any) -> EmbodimentSpec:
    """The embodiment whose actions a policy emits: its `embodiment` attribute, else the simulator's ALOHA."""
    spec = getattr(policy, "embodiment", None)
    return spec if isinstance(spec, EmbodimentSpec) else ALOHA


def check_chunk(chunk: Any, action_dim: int, source: str = "policy") -> np.ndarray:
    """A policy's chunk as float64 [n, action_dim]; anything else is a DataError naming the policy."""
    try:
        array = np.asarray(chunk, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{source}.act() returned {type(chunk).__name__}, not an array of actions: {exc}") from exc
    if array.size == 0:
        return np.zeros((0, action_dim))
    if array.ndim == 1 and array.shape[0] == action_dim:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != action_dim:
        raise DataError(f"{source}.act() must return actions [n, {action_dim}], got shape {array.shape} "
                        f"({action_dim} is its embodiment's action size)")
    if not np.isfinite(array).all():
        raise DataError(f"{source}.act() returned NaN or inf actions (rows "
                        f"{json.dumps(np.nonzero(~np.isfinite(array).all(1))[0][:5].tolist())})")
    return array
