"""Policies that act in the simulator (and on a robot): the protocol and the built-ins.

`scripted` (ACT's expert), `replay` (an IDM on the expert's frames) and `vidar` (pi = I o G with
test-time scaling) register under the entry-point group `vidar.policies`, as a third party's would.
"""

from vidar.policies.base import ChunkedPlan, Policy, build_policy, embodiment_of
from vidar.protocol import EpisodeContext, Observation, check_chunk

__all__ = ["ChunkedPlan", "EpisodeContext", "Observation", "Policy", "build_policy", "check_chunk", "embodiment_of"]
