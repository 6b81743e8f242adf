"""`action`: judge each candidate by the actions the inverse dynamics model reads from it (no external weights).

A physically plausible imagined video decodes into a smooth trajectory within the robot's joint limits;
hallucinated frames decode into jumps. The terms, each 0 at best and negative otherwise, are in
fractions of each joint's range per frame (grippers 0..1), averaged over joints and frames:
- `velocity`, `acceleration`, `jerk`: the mean absolute first, second and third differences;
- `limits`: the mean amount by which actions leave the embodiment's limits.
This is how a simulator user gets test-time scaling without CLIP or GPT-4o.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from vidar.rerank.base import Candidates, Ranking, Reranker, check_weights, joint_limits

TERMS = ("velocity", "acceleration", "jerk", "limits")
DEFAULT_WEIGHTS = {"velocity": 0.0, "acceleration": 1.0, "jerk": 1.0, "limits": 10.0}


class ActionReranker(Reranker):
    """Weighted smoothness and joint-limit terms of the IDM-decoded action trajectories."""

    def __init__(self, weights: Mapping[str, float] | None = None):
        self.weights = check_weights({**DEFAULT_WEIGHTS, **(weights or {})}, TERMS, "action")

    def rank(self, candidates: Candidates) -> Ranking:
        actions = candidates.actions().float()  # [K, T, A]
        low, high = joint_limits(candidates, actions, "action")
        scale = (high - low).clamp_min(1e-6)
        unit = actions / scale
        terms = {}
        diff = unit
        for name in ("velocity", "acceleration", "jerk"):
            diff = diff[:, 1:] - diff[:, :-1]
            terms[name] = -diff.abs().mean(dim=(1, 2)) if diff.shape[1] else torch.zeros(len(actions))
        excess = (low - actions).clamp_min(0) + (actions - high).clamp_min(0)
        terms["limits"] = -(excess / scale).mean(dim=(1, 2))
        return Ranking.from_terms(terms, self.weights)
