"""How the MuJoCo ALOHA simulator renders and records by default: conf/render/sim.yaml, read once.

That file is the one home of these numbers: the commands compose it (`render.height=...` on any of them),
and the library's Python defaults (the environment, collection, evaluation, the replay policy) are these.
"""

from __future__ import annotations

from vidar.paths import shipped_config

_SHIPPED = shipped_config("render", "sim.yaml")

HEIGHT: int = int(_SHIPPED.height)
"""Per-camera render height (pixels)."""
WIDTH: int = int(_SHIPPED.width)
"""Per-camera render width (pixels)."""
FRAME_STRIDE: int = int(_SHIPPED.frame_stride)
"""Recorded episodes keep every k-th control step."""
