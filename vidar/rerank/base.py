"""The reranker interface: K imagined candidates (+ the observation they start from) -> K scores and details.

A reranker is registered under the entry-point group `vidar.rerankers`, built with the keyword arguments
of its Hydra node `reranker.params`, and asked `rank(candidates)`; the highest score wins and a tie goes
to the lowest index (the paper's rule). `details` holds, per candidate, the named terms behind its score,
which the policy logs. A reranker that needs the actions of every candidate (e.g. `action`) reads
`candidates.actions()`: they are decoded once by the policy's inverse dynamics model and reused for the
chosen candidate.

A reranker that falls back at run time (e.g. `vlm` when its endpoint gives no answer) puts the reason
under `fallback` in the details; the Vidar policy counts such rankings per episode and the evaluation's
results.json sums them (`fallbacks`). A reranker with per-stream state (`vlm`'s call log) defines
`fork()`, called for every robot `vidar serve` answers; others are shared.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from vidar.embodiment import ALOHA, EmbodimentSpec
from vidar.errors import ConfigError, PluginError
from vidar.registry import describe


def best_index(scores: Tensor) -> int:
    """Index of the highest score; a tie goes to the lowest index (the paper's rule)."""
    if scores.dim() != 1 or scores.numel() == 0:
        raise ValueError(f"expected K scores as a 1-D tensor, got shape {tuple(scores.shape)}")
    best = scores.max()
    return int(torch.nonzero(scores == best)[0, 0])


ActionDecoder = Callable[[Tensor], Tensor]
"""frames [T, 3, H, W] in [-1, 1] -> real-unit actions [T, A] (one per frame)."""


@dataclass
class Candidates:
    """What a reranker judges: K videos imagined from one observation for one instruction."""

    videos: Tensor
    """[K, T, 3, H, W] in [-1, 1]; frame 0 is the conditioning observation."""
    observation: Tensor
    """[3, H, W] in [-1, 1]: the unified frame the videos start from."""
    instruction: str
    fps: float = 8.0
    embodiment: EmbodimentSpec = ALOHA
    decode: ActionDecoder | None = None
    _actions: Tensor | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.videos.dim() != 5 or self.videos.shape[2] != 3:
            raise ValueError(f"candidate videos must be [K, T, 3, H, W], got {tuple(self.videos.shape)}")
        if self.observation.shape != self.videos.shape[2:]:
            raise ValueError(f"the observation {tuple(self.observation.shape)} does not match the videos' frames "
                             f"{tuple(self.videos.shape[2:])}")

    def __len__(self) -> int:
        return self.videos.shape[0]

    @property
    def decoded(self) -> bool:
        """Whether `actions()` has run (a reranker asked for them), so they can be reused for free."""
        return self._actions is not None

    def actions(self) -> Tensor:
        """Every candidate's actions [K, T, A], decoded once (needs `decode`)."""
        if self._actions is None:
            if self.decode is None:
                raise ConfigError("this reranker scores decoded actions, but no inverse dynamics model was given; "
                                  "use it inside the vidar policy (policy=vidar) or pass `decode`")
            self._actions = torch.stack([self.decode(video) for video in self.videos])
        return self._actions


@dataclass
class Ranking:
    """K scores (higher is better) and, per candidate, the named terms behind each score."""

    scores: Tensor
    details: list[dict[str, Any]]

    @property
    def best(self) -> int:
        """The candidate to keep."""
        return best_index(self.scores)

    @staticmethod
    def from_terms(terms: Mapping[str, Tensor], weights: Mapping[str, float]) -> Ranking:
        """score = sum of weight * term over the terms (each [K]); details keep every term and the score."""
        scores = sum(float(weights.get(name, 1.0)) * value.float() for name, value in terms.items())
        details = [{name: round(float(value[k]), 6) for name, value in terms.items()} for k in range(len(scores))]
        for k, detail in enumerate(details):
            detail["score"] = round(float(scores[k]), 6)
        return Ranking(scores, details)


class Reranker(ABC):
    """Scores K candidates; `max_candidates` caps K (1 for `none`: test-time scaling off)."""

    max_candidates: int | None = None

    @abstractmethod
    def rank(self, candidates: Candidates) -> Ranking:
        """K scores and per-candidate details."""

    def select(self, candidates: Candidates) -> int:
        """The index of the candidate to keep."""
        return self.rank(candidates).best


def checked_ranking(reranker: Reranker, candidates: Candidates) -> Ranking:
    """`reranker.rank(candidates)` held to the contract: K finite scores (a 1-D tensor) and K details (dicts).

    A violation is a PluginError naming the reranker and its distribution (what `builders.create_plugin`
    recorded on it as `plugin_entry`), never a silent pick of the wrong candidate or an IndexError later.
    """
    k = len(candidates)
    ranking = reranker.rank(candidates)
    who = describe(reranker, "reranker")
    if not isinstance(ranking, Ranking):
        raise PluginError(f"{who}: rank() returned a {type(ranking).__name__}, not a vidar.rerank.Ranking")
    scores = torch.as_tensor(ranking.scores)
    if scores.dim() != 1 or scores.numel() != k:
        raise PluginError(f"{who}: rank() returned scores of shape {tuple(scores.shape)} for {k} candidates; "
                          f"it must return one score per candidate, shape ({k},)")
    if not torch.isfinite(scores.float()).all():
        raise PluginError(f"{who}: rank() returned NaN or infinite scores {scores.tolist()}")
    if len(ranking.details) != k or not all(isinstance(d, dict) for d in ranking.details):
        raise PluginError(f"{who}: rank() returned {len(ranking.details)} details for {k} candidates; it must "
                          "return one dict of named terms per candidate")
    return ranking


def joint_limits(candidates: Candidates, actions: Tensor, reranker: str) -> tuple[Tensor, Tensor]:
    """The embodiment's lower and upper action limits [A], as tensors beside `actions`; a ConfigError naming
    `reranker` when the embodiment's spec gives none."""
    limits = candidates.embodiment.action_limits
    if limits is None:
        raise ConfigError(f"reranker '{reranker}' needs the joint limits of embodiment "
                          f"'{candidates.embodiment.name}', which its spec does not give")
    low, high = (torch.tensor(v, dtype=actions.dtype, device=actions.device) for v in limits)
    return low, high


def check_weights(weights: Mapping[str, float], known: tuple[str, ...], name: str) -> dict[str, float]:
    """A reranker's term weights, refusing unknown term names."""
    unknown = sorted(set(weights) - set(known))
    if unknown:
        raise ConfigError(f"reranker '{name}' has no terms {unknown}; its terms are: {', '.join(known)}")
    return {term: float(weights.get(term, 1.0)) for term in known}
