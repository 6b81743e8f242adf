"""`heuristic`: a model-free reranker for what the paper's ranking prompt checks, measured on pixels.

Four terms, each 0 for a perfect video and negative otherwise (weights in `reranker.params.weights`):
- `abrupt`: no patch appears or vanishes abruptly: the largest frame-to-frame change of any image
  patch, relative to the video's typical patch change (log scale).
- `first_frame`: the first generated frame agrees with the observation: its change from the
  observation, relative to the video's typical frame-to-frame change (log scale).
- `views`: the three views of the unified frame move together (an arm moving in the top view moves
  its wrist camera too): 1 minus the mean correlation of the top view's motion over time with each
  wrist view's motion.
- `smooth`: smooth motion: the mean second difference of the frames relative to the first (log scale).
The instruction is not judged; use `clip` or `vlm` for agreement with the task.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from vidar.data.observation import layout
from vidar.rerank.base import Candidates, Ranking, Reranker, check_weights

TERMS = ("abrupt", "first_frame", "views", "smooth")


class HeuristicReranker(Reranker):
    """Weighted sum of the four pixel terms above; `patch` is the side of the patches `abrupt` compares."""

    def __init__(self, patch: int = 8, eps: float = 1e-3, weights: Mapping[str, float] | None = None):
        self.patch, self.eps = int(patch), float(eps)
        self.weights = check_weights(weights or {}, TERMS, "heuristic")

    def rank(self, candidates: Candidates) -> Ranking:
        videos = candidates.videos.float()
        if videos.shape[1] < 3:
            raise ValueError(f"the heuristic reranker needs videos of at least 3 frames, got {videos.shape[1]}")
        change = (videos[:, 1:] - videos[:, :-1]).abs().mean(dim=2)  # [K, T-1, H, W]
        typical = change.mean(dim=(1, 2, 3))
        terms = {
            "abrupt": -torch.log1p(self._abrupt(change)),
            "first_frame": -torch.log1p(self._first_frame(videos, candidates.observation.float()) / (typical + self.eps)),
            "views": self._views(change, candidates),
            "smooth": -torch.log1p((videos[:, 2:] - 2 * videos[:, 1:-1] + videos[:, :-2]).abs().mean(dim=(1, 2, 3, 4))
                                   / (typical + self.eps)),
        }
        return Ranking.from_terms(terms, self.weights)

    def _abrupt(self, change: Tensor) -> Tensor:
        """Largest patch change over the median patch change, per candidate."""
        k, t = change.shape[:2]
        patches = F.avg_pool2d(change.reshape(k * t, 1, *change.shape[-2:]), self.patch, ceil_mode=True)
        patches = patches.reshape(k, -1)
        return patches.amax(dim=1) / (patches.median(dim=1).values + self.eps)

    @staticmethod
    def _first_frame(videos: Tensor, observation: Tensor) -> Tensor:
        """Mean absolute difference between the first generated frame and the observation."""
        first = videos[:, 1] if videos.shape[1] > 1 else videos[:, 0]
        return (first - observation[None]).abs().mean(dim=(1, 2, 3))

    def _views(self, change: Tensor, candidates: Candidates) -> Tensor:
        """-(1 - mean correlation of the first view's motion with every other view's), 0 for one view."""
        spec = candidates.embodiment
        regions = list(layout(spec, *change.shape[-2:]).values())
        if len(regions) < 2 or change.shape[1] < 2:
            return torch.zeros(change.shape[0])
        motion = torch.stack([change[:, :, y0:y1, x0:x1].mean(dim=(2, 3)) for y0, y1, x0, x1 in regions], dim=1)
        motion = motion - motion.mean(dim=2, keepdim=True)  # [K, views, T-1]
        norm = motion.norm(dim=2).clamp_min(self.eps)
        correlation = (motion[:, :1] * motion[:, 1:]).sum(dim=2) / (norm[:, :1] * norm[:, 1:])
        return -(1 - correlation.mean(dim=1))
