"""`vidar`: the method itself, pi = I o G with test-time scaling.

From the latest observation (three views -> one unified frame) and the instruction, G imagines K
candidate futures in one batched call, the reranker keeps one, the IDM reads an action from each of its
frames, and the actions, interpolated from the clip rate to the robot's control rate, are executed. Two modes:
- `open_loop`: the whole imagined video is executed before the next plan (the paper's real robot);
- `receding_horizon`: only the first `replan_every` frames are executed, then G plans again from the
  observation reached (the authors' simulator client).

`settings` (the typed, checked policy node; defaults in conf/policy/vidar.yaml), `policy` (VidarPolicy),
`build` (from runs or live models). The observation processor, camera views -> the unified frame in
[-1, 1] and the prompt, is shared with training data, serving and `generate`: `vidar.data.observation`.
"""

from vidar.policies.vidar.build import build, from_parts, simulator_default
from vidar.policies.vidar.policy import Plan, VidarPolicy
from vidar.policies.vidar.settings import MODES, VidarSettings

__all__ = ["MODES", "Plan", "VidarPolicy", "VidarSettings", "build", "from_parts", "simulator_default"]
