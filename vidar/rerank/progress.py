"""`progress`: scores each imagined clip by how far through the task it gets, as a progress model trained on
the demonstrations reads its frames (`vidar.progress`), with plausibility terms beside it.

Terms (weights in `reranker.params.weights`; the score is their weighted sum):
- `progress`: the progress the clip's last frame reaches (0 to 1).
- `regress`: minus the total progress lost between consecutive frames (0 for a clip that never goes back).
- `plausible`: the `heuristic` reranker's score of the clip (pixel plausibility, 0 at best).

The model is `model` (a weights file), else the progress stage's weights of `run`
(RUN/progress/weights.safetensors); the Vidar policy passes its own run when neither is set.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from vidar.errors import ConfigError
from vidar.progress import load_progress_model
from vidar.rerank.base import Candidates, Ranking, Reranker, check_weights
from vidar.rerank.heuristic import HeuristicReranker

TERMS = ("progress", "regress", "plausible")
WEIGHTS = "progress/weights.safetensors"
"""Where a run keeps its progress model."""


class ProgressReranker(Reranker):
    """Weighted sum of the terms above; `batch` frames go through the progress model at once."""

    def __init__(self, run: str | None = None, model: str | None = None, weights: Mapping[str, float] | None = None,
                 batch: int = 64) -> None:
        if model is None and run is None:
            raise ConfigError("reranker=progress needs its progress model: reranker.params.model=FILE, or "
                              "reranker.params.run=RUN (the Vidar policy gives its own run when neither is set)")
        self.path = Path(str(model)).expanduser() if model is not None else Path(str(run)).expanduser() / WEIGHTS
        self.model = load_progress_model(self.path)
        self.device = torch.device("cpu")  # where the model's weights are; moved once to the candidates' device
        self.weights = check_weights(weights or {}, TERMS, "progress")
        self.batch = int(batch)
        self.plausibility = HeuristicReranker() if self.weights["plausible"] else None

    @torch.no_grad()
    def clip_progress(self, videos: torch.Tensor) -> torch.Tensor:
        """Progress [K, T] of every frame of videos [K, T, 3, H, W]."""
        frames = videos.flatten(0, 1).float()
        if frames.device != self.device:
            self.model.to(frames.device)
            self.device = frames.device
        values = torch.cat([self.model(part) for part in frames.split(self.batch)])
        return values.view(videos.shape[:2])

    def rank(self, candidates: Candidates) -> Ranking:
        p = self.clip_progress(candidates.videos)
        terms = {"progress": p[:, -1], "regress": -(p[:, :-1] - p[:, 1:]).clamp(min=0).sum(dim=1)}
        if self.plausibility is not None:
            terms["plausible"] = self.plausibility.rank(candidates).scores
        ranking = Ranking.from_terms(terms, self.weights)
        for detail, row in zip(ranking.details, p):
            detail["first"] = round(float(row[0]), 6)
        return ranking
