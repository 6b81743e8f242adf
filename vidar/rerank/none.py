"""`none`: no test-time scaling. The policy samples one candidate (K = 1) and keeps it."""

from __future__ import annotations

import torch

from vidar.rerank.base import Candidates, Ranking, Reranker


class NoReranker(Reranker):
    """K = 1: every candidate scores 0, so the first (the only one) is kept."""

    max_candidates = 1

    def rank(self, candidates: Candidates) -> Ranking:
        return Ranking(torch.zeros(len(candidates)), [{"score": 0.0} for _ in range(len(candidates))])
