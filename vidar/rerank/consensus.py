"""`consensus`: keep the candidate whose decoded trajectory the other candidates agree with most (the medoid).

K samples of one video model from one observation are K guesses at the same future. A guess that an
outlier makes alone (a hallucinated grasp, a cube that jumps) is less likely to be executable than the
future most samples share, so this reranker picks the candidate closest to all the others, a sample-based
estimate of the plan's mode. It needs no weights beyond the policy's IDM.

Term (`reranker.params.weights`): `agreement`, minus the mean distance from a candidate's actions to each
other candidate's, in fractions of each joint's range (grippers 0..1), averaged over joints and frames
(0 when all K agree). With K = 2 both candidates are equally far from each other, so the tie goes to the
first: use K >= 3.
"""

from __future__ import annotations

from collections.abc import Mapping

from vidar.rerank.base import Candidates, Ranking, Reranker, check_weights, joint_limits

TERMS = ("agreement",)


class ConsensusReranker(Reranker):
    """The medoid of the K decoded action trajectories wins."""

    def __init__(self, weights: Mapping[str, float] | None = None) -> None:
        self.weights = check_weights(weights or {}, TERMS, "consensus")

    def rank(self, candidates: Candidates) -> Ranking:
        actions = candidates.actions().float()  # [K, T, A]
        low, high = joint_limits(candidates, actions, "consensus")
        unit = (actions / (high - low).clamp_min(1e-6)).flatten(1)  # [K, T * A]
        distance = (unit[:, None] - unit[None]).abs().mean(dim=2)  # [K, K], 0 on the diagonal
        others = max(len(candidates) - 1, 1)
        return Ranking.from_terms({"agreement": -distance.sum(dim=1) / others}, self.weights)
