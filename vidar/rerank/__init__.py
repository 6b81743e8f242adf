"""Rerankers for test-time scaling: score K imagined videos, keep the best."""

from vidar.rerank.base import Candidates, Ranking, Reranker, best_index

__all__ = ["Candidates", "Ranking", "Reranker", "best_index"]
