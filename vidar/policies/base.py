"""The policy protocol: what the simulator evaluation (and `vidar serve`) asks of every policy.

A policy is reset at the start of every episode with an `EpisodeContext` and then asked, again and
again, for a chunk of actions: `act(observation, instruction)` returns float [n, action_dim] actions of
the policy's embodiment (its `embodiment` attribute, an `EmbodimentSpec`; the simulator's ALOHA when it
has none: 14 absolute joint positions, grippers 0 closed .. 1 open) that the evaluator executes
open-loop, one per control step (50 Hz in the simulator), before it calls `act` again with the observation reached. An empty chunk
ends the episode. A policy whose actions come from imagined video (pi = I o G) may also define
`imagined_frames()`; the evaluator then writes its imagined frames beside the executed ones.

Optional hooks: `episode_info()` (a dict the evaluator stores with the episode's results, e.g. the
chosen candidate and timings of every chunk) and `extra_videos()` ({name: uint8 [T, H, W, 3]}, written
beside the rollout video, e.g. the first chunk's K candidates). For serving (`vidar serve`, one episode
stream per connected robot): `fork()` (an independent copy for another robot that shares the models
and need not keep per-episode history, since a connection may stay open for days; without it the
server deep-copies), `chunk_info()` (what the last act() decided: chosen candidate,
scores, timings, sent with the reply), `chunk_steps` (the usual chunk length, announced to clients) and
a classmethod `act_batch(policies, observations, instructions)` acting for several copies at once
(the server batches concurrent requests through it). It returns one entry per policy: the chunk, or the
exception that this policy's request alone raised, so that one bad request fails alone while the others
are answered from the same call; an exception raised by `act_batch` itself fails the whole batch.

Policies are plugins like backbones and rerankers: a factory registered under the entry-point group
`vidar.policies` takes the policy's Hydra node (`conf/policy/<name>.yaml`) and returns a `Policy`. The
built-ins (`scripted`, `replay`, `vidar`) register exactly so; a node's `name` may also be
`package.module:function`, a factory of another package.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
from omegaconf import DictConfig, OmegaConf

from vidar import registry
from vidar.errors import ConfigError, PluginError
from vidar.protocol import EpisodeContext, Observation, Policy, embodiment_of

__all__ = ["ChunkedPlan", "EpisodeContext", "Observation", "Policy", "act_batch", "attempt", "build_policy", "embodiment_of", "fork", "unwrap"]

log = logging.getLogger(__name__)
T = TypeVar("T")


PolicyFactory = Callable[[DictConfig], Policy]


class ChunkedPlan:
    """A precomputed open-loop plan [T, A] handed out `chunk` rows at a time (the rest when chunk is None)."""

    def __init__(self, chunk: int | None = None) -> None:
        if chunk is not None and int(chunk) < 1:
            raise ConfigError(f"policy.chunk must be a positive number of steps or null, got {chunk}")
        self.chunk = None if chunk is None else int(chunk)
        self.plan = np.zeros((0, 0), dtype=np.float32)
        self.cursor = 0

    def start(self, plan: np.ndarray) -> None:
        """Begin handing out `plan` from its first row."""
        self.plan = np.asarray(plan, dtype=np.float32)
        self.cursor = 0

    def next_chunk(self) -> np.ndarray:
        """The next rows of the plan; after its end, its last row held (the arm stays where it is)."""
        if len(self.plan) == 0:
            raise ConfigError("the policy was asked to act before reset(); call reset(EpisodeContext(...)) first")
        n = self.chunk or max(len(self.plan) - self.cursor, 1)
        rows = self.plan[self.cursor:self.cursor + n]
        if len(rows) < n:
            rows = np.concatenate([rows, np.repeat(self.plan[-1:], n - len(rows), axis=0)])
        self.cursor += n
        return rows


def fork(policy: Policy) -> Policy:
    """An independent copy of `policy` for another episode stream: its own `fork()` (sharing models), else a deep copy."""
    own = getattr(policy, "fork", None)
    return own() if callable(own) else copy.deepcopy(policy)


def act_batch(policies: Sequence[Policy], observations: Sequence[Observation],
              instructions: Sequence[str]) -> list[np.ndarray | Exception]:
    """Each policy's next chunk, or the exception its request alone raised (nothing is acted on twice).

    Policies of one class with an `act_batch` classmethod are acted on in one call to it; an exception it raises
    has no single owner, so it is every policy's entry. Otherwise each policy acts on its own.
    """
    batched = getattr(type(policies[0]), "act_batch", None)
    if len(policies) > 1 and callable(batched) and all(type(p) is type(policies[0]) for p in policies):
        outcomes = attempt(lambda: list(batched(policies, observations, instructions)))
        if isinstance(outcomes, Exception):
            return [outcomes] * len(policies)
        if len(outcomes) != len(policies):
            error = PluginError(f"{type(policies[0]).__name__}.act_batch returned {len(outcomes)} chunks for "
                                f"{len(policies)} policies; it must return one chunk (or exception) per policy")
            return [error] * len(policies)
        return outcomes
    return [attempt(policy.act, observation, instruction)
            for policy, observation, instruction in zip(policies, observations, instructions)]


def attempt(function: Callable[..., T], *args: Any) -> T | Exception:
    """`function(*args)`, or the exception it raised (for `act_batch` entries)."""
    try:
        return function(*args)
    except Exception as error:  # noqa: BLE001 - returned, as the act_batch contract says
        return error


def unwrap(outcome: T | Exception) -> T:
    """An `act_batch` entry as act() gives it: the chunk, or its exception raised."""
    if isinstance(outcome, Exception):
        raise outcome
    return outcome


def build_policy(node: DictConfig | dict | str) -> Policy:
    """The policy that `node` names (`name`, plus the factory's own keys); a bare string is a name."""
    if isinstance(node, str):
        node = {"name": node}
    if not OmegaConf.is_config(node):
        node = OmegaConf.create(node)
    name = node.get("name")
    if name is None:
        raise ConfigError(f"the policy config has no `name`; choose one of: {', '.join(registry.list_names('policy'))}")
    name = str(name)
    factory = _import_factory(name) if ":" in name else registry.load("policy", name)
    policy = factory(node)
    if not isinstance(policy, Policy):
        raise ConfigError(f"policy '{name}' built a {type(policy).__name__}, which has no reset()/act()")
    return policy


def _import_factory(path: str) -> PolicyFactory:
    try:
        return registry.import_object(path)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"policy '{path}': cannot import the factory ({type(exc).__name__}: {exc})") from exc
