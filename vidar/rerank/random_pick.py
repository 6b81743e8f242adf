"""`random`: a uniformly random pick among the K candidates, the control a reranker must beat at the same K."""

from __future__ import annotations

import torch

from vidar.rerank.base import Candidates, Ranking, Reranker


class RandomReranker(Reranker):
    """Scores drawn uniformly in [0, 1) from a generator seeded once (`seed`): the same calls in the same order
    give the same picks."""

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def rank(self, candidates: Candidates) -> Ranking:
        scores = torch.rand(len(candidates), generator=self.generator)
        return Ranking(scores, [{"score": round(float(s), 6)} for s in scores])

    def fork(self) -> RandomReranker:
        """A reranker of its own for another stream (`vidar serve`), starting from the same seed."""
        return RandomReranker(self.seed)
