"""`sharpness`: prefer the candidate whose frames are sharpest (blur is a common generation failure)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vidar.rerank import Candidates, Ranking, Reranker

_LAPLACIAN = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])


class SharpnessReranker(Reranker):
    """Score = mean variance of the Laplacian of the grey frames."""

    def __init__(self, frames: int = 6):
        self.frames = int(frames)

    def rank(self, candidates: Candidates) -> Ranking:
        videos = candidates.videos
        k, t = videos.shape[:2]
        index = torch.linspace(0, t - 1, min(self.frames, t)).round().long()
        grey = videos[:, index].mean(dim=2, keepdim=False).flatten(0, 1)[:, None]  # [K*F, 1, H, W]
        edges = F.conv2d(grey, _LAPLACIAN.to(grey)[None, None], padding=1)
        scores = edges.flatten(1).var(dim=1).view(k, -1).mean(dim=1)
        return Ranking(scores, [{"sharpness": float(s)} for s in scores])
