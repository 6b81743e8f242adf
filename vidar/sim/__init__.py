"""MuJoCo ALOHA simulation: gym-aloha's tasks with seeded scenes, scripted experts and cheap rendering.

Rendering is headless: MUJOCO_GL defaults to EGL, set here before mujoco or dm_control is imported.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

# Triton (torch's compiler, which lightning, timm and torchvision load) and Mesa's software GL (what MuJoCo
# renders with on a CPU machine) each bring their own LLVM: triton must load first, or importing it later
# segfaults. MuJoCo is imported only inside this package, so this is the one place that needs it.
try:
    import triton  # noqa: F401
except ImportError:
    pass

from vidar.sim.env import CAMERAS, FPS, MAX_REWARD, TASKS, AlohaSim, EndEffectorSim, Observation  # noqa: E402
from vidar.sim.scene import SPLITS, SceneParams, apply_scene, sample_scene  # noqa: E402

__all__ = [
    "CAMERAS", "FPS", "MAX_REWARD", "SPLITS", "TASKS", "AlohaSim", "EndEffectorSim", "Observation", "SceneParams",
    "apply_scene", "sample_scene",
]
