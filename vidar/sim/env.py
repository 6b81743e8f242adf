"""AlohaSim: gym-aloha's bimanual ViperX tasks in MuJoCo, rendering only the frames that are asked for.

The physics, the tasks and their rewards are gym-aloha's own (`gym_aloha.tasks.sim`); vidar only
drops the three 480x640 renders gym-aloha's `get_observation` makes every step, adds scene
randomisation (`vidar.sim.scene`) and validates actions. `EndEffectorSim` is the mocap variant of
the same tasks that the scripted experts plan in.
"""

from __future__ import annotations

import collections
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass


import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from gym_aloha.constants import ASSETS_DIR, DT, normalize_puppet_gripper_position
from gym_aloha.tasks import sim as gym_sim
from gym_aloha.tasks import sim_end_effector as gym_ee
from gym_aloha.utils import sample_box_pose, sample_insertion_pose

from vidar import rendering
from vidar.embodiment import ALOHA
from vidar.errors import ConfigError, DataError
from vidar.protocol import CONTROL_HZ, Observation
from vidar.sim.scene import SceneParams, apply_scene, check_split, sample_scene, scene_model

logger = logging.getLogger(__name__)

TASKS: dict[str, str] = {
    "transfer_cube": "pick up the red cube with the right arm and hand it over to the left arm",
    "insertion": (
        "pick up the socket with the left arm and the peg with the right arm and insert the peg into the socket"
    ),
}
CAMERAS = ("top", "left_wrist", "right_wrist")
FPS = int(CONTROL_HZ)
MAX_REWARD = 4
ACTION_DIM = ALOHA.action_dim
GRIPPER_INDICES = ALOHA.gripper_indices
# gym-aloha renders shadows with a 4096 map for 640 px wide frames; smaller frames keep that texel density.
_SHADOW_TEXELS_PER_PIXEL = 4096 / 640


class _StateObservation:
    """Mixin for gym-aloha's tasks: their observation without the three 480x640 renders."""

    def get_observation(self, physics) -> collections.OrderedDict:
        """qpos, qvel and object state only; images come from `AlohaSim.render` on request."""
        return collections.OrderedDict(
            qpos=self.get_qpos(physics), qvel=self.get_qvel(physics), env_state=self.get_env_state(physics)
        )


class _TransferCubeTask(_StateObservation, gym_sim.TransferCubeTask):
    """gym-aloha's joint-space cube transfer, no rendering in step."""


class _InsertionTask(_StateObservation, gym_sim.InsertionTask):
    """gym-aloha's joint-space peg insertion, no rendering in step."""


class _SeededPose:
    """Mixin for gym-aloha's end-effector tasks: their object pose, unseeded there, comes from the caller."""

    object_pose: np.ndarray | None = None

    def initialize_episode(self, physics) -> None:
        """gym-aloha's reset of robots and mocaps, then the caller's object pose (qpos after the 16 arm joints)."""
        super().initialize_episode(physics)
        physics.data.qpos[16:16 + len(self.object_pose)] = self.object_pose


class _TransferCubeEETask(_SeededPose, _StateObservation, gym_ee.TransferCubeEndEffectorTask):
    """gym-aloha's mocap cube transfer with a seeded cube pose."""


class _InsertionEETask(_SeededPose, _StateObservation, gym_ee.InsertionEndEffectorTask):
    """gym-aloha's mocap peg insertion with seeded peg and socket poses."""


_JOINT = {"transfer_cube": ("bimanual_viperx_transfer_cube.xml", _TransferCubeTask),
          "insertion": ("bimanual_viperx_insertion.xml", _InsertionTask)}
_END_EFFECTOR = {"transfer_cube": ("bimanual_viperx_end_effector_transfer_cube.xml", _TransferCubeEETask),
                 "insertion": ("bimanual_viperx_end_effector_insertion.xml", _InsertionEETask)}


def check_task(task: str) -> str:
    """Return `task` or raise ConfigError listing the tasks."""
    if task not in TASKS:
        raise ConfigError(f"unknown sim task {task!r}; choose one of: {', '.join(TASKS)}")
    return task


def object_pose(task: str, seed: int) -> np.ndarray:
    """gym-aloha's seeded object pose: cube [7] or peg then socket [14] (xyz + wxyz quaternion each)."""
    if check_task(task) == "transfer_cube":
        return np.asarray(sample_box_pose(seed), dtype=np.float64)
    return np.concatenate(sample_insertion_pose(seed)).astype(np.float64)


def build_physics(task: str) -> dm_mujoco.Physics:
    """gym-aloha's joint-space model of `task` plus vidar's scene slots, as a dm_control Physics."""
    return dm_mujoco.Physics.from_model(wrapper.MjModel(scene_model(ASSETS_DIR / _JOINT[check_task(task)][0])))


def _environment(physics: dm_mujoco.Physics, task) -> control.Environment:
    """dm_control environment stepping at gym-aloha's DT (50 Hz), as gym-aloha builds it."""
    return control.Environment(physics, task, time_limit=float("inf"), control_timestep=DT,
                               n_sub_steps=None, flat_observation=False)


class _RewardTracking:
    """gym-aloha's reward after the last step and the best of the episode, kept by `_record_reward`."""

    _reward: int = 0
    _max_reward: int = 0

    def _record_reward(self, reward: float | None) -> None:
        self._reward = int(reward or 0)
        self._max_reward = max(self._max_reward, self._reward)

    @property
    def reward(self) -> int:
        """gym-aloha's reward (0..4) after the last step."""
        return self._reward

    @property
    def max_reward_reached(self) -> int:
        """Highest reward of the episode so far."""
        return self._max_reward


_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
"""Everything MuJoCo needs to continue a rollout bit for bit: time, qpos, qvel, act, warm start, controls, ..."""


@dataclass(frozen=True)
class SimSnapshot:
    """An AlohaSim's state at one step of one episode (`AlohaSim.snapshot`), to `restore` and branch from."""

    seed: int
    physics: np.ndarray
    counters: tuple[int, int, int, int, int]  # steps, reward, best reward, clipped steps, clipped arm steps


class AlohaSim(_RewardTracking):
    """A gym-aloha task with seeded object poses and scenes; renders only on request."""

    def __init__(self, task: str, split: str = "clean", height: int = rendering.HEIGHT, width: int = rendering.WIDTH,
                 cameras: Sequence[str] = CAMERAS, max_steps: int = 400) -> None:
        self._task_name = check_task(task)
        self.split = check_split(split)
        self.cameras = tuple(cameras)
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or not self.cameras:
            raise ConfigError(f"unknown sim camera(s) {unknown or 'none given'}; choose from: {', '.join(CAMERAS)}")
        if height < 1 or width < 1 or max_steps < 1:
            raise ConfigError(
                f"sim height, width and max_steps must be positive, got {height}, {width} and {max_steps}"
            )
        self.height, self.width, self.max_steps = int(height), int(width), int(max_steps)
        self.physics = build_physics(task)
        self._task = _JOINT[task][1]()
        self._env = _environment(self.physics, self._task)
        self._low, self._high = _action_bounds(self.physics.model.ptr)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._seed: int | None = None
        self._steps = 0
        self._reward = 0
        self._max_reward = 0
        self.clipped_steps = 0
        self.clipped_arm_steps = 0
        self.scene: SceneParams | None = None

    @property
    def task(self) -> str:
        """Task name."""
        return self._task_name

    @property
    def instruction(self) -> str:
        """The task's default instruction text."""
        return TASKS[self._task_name]

    @property
    def seed(self) -> int | None:
        """Seed of the current episode (None before the first reset)."""
        return self._seed

    @property
    def success(self) -> bool:
        """Whether the episode reached the maximum reward."""
        return self._max_reward == MAX_REWARD

    @property
    def steps(self) -> int:
        """Steps taken since the last reset."""
        return self._steps

    @property
    def done(self) -> bool:
        """Whether the episode has used its `max_steps`."""
        return self._steps >= self.max_steps

    @property
    def action_low(self) -> np.ndarray:
        """Lower action bounds [14]: the arm joints' `jnt_range`, 0 for grippers."""
        return self._low.copy()

    @property
    def action_high(self) -> np.ndarray:
        """Upper action bounds [14]: the arm joints' `jnt_range`, 1 for grippers."""
        return self._high.copy()

    def reset(self, seed: int, render: bool = True) -> Observation:
        """Start an episode: gym-aloha's object pose and the split's scene for `seed`."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"sim seed must be a non-negative integer, got {seed!r}")
        self._seed = int(seed)
        self.scene = sample_scene(self.split, self._seed)
        apply_scene(self.physics, self.scene)
        gym_sim.BOX_POSE[0] = object_pose(self._task_name, self._seed)
        timestep = self._env.reset()
        self._steps = self._reward = self._max_reward = self.clipped_steps = self.clipped_arm_steps = 0
        return self._observation(timestep.observation, render)

    def step(self, action: np.ndarray, render: bool = True) -> Observation:
        """Apply one absolute joint action [14] (clipped to the joint limits) for DT seconds."""
        if self._seed is None:
            raise RuntimeError("AlohaSim.step called before reset; call reset(seed) first")
        target = self._checked_action(action)
        timestep = self._env.step(target)
        self._steps += 1
        self._record_reward(timestep.reward)
        return self._observation(timestep.observation, render)

    def snapshot(self) -> SimSnapshot:
        """The state now (physics, step count, rewards, clipping counts), to come back to with `restore`."""
        if self._seed is None:
            raise RuntimeError("AlohaSim.snapshot called before reset; call reset(seed) first")
        m, d = self.physics.model.ptr, self.physics.data.ptr
        state = np.empty(mujoco.mj_stateSize(m, _STATE), dtype=np.float64)
        mujoco.mj_getState(m, d, state, _STATE)
        counters = (self._steps, self._reward, self._max_reward, self.clipped_steps, self.clipped_arm_steps)
        return SimSnapshot(self._seed, state, counters)

    def restore(self, snapshot: SimSnapshot) -> None:
        """Go back to `snapshot`, taken in this episode: the same actions then give the same steps, bit for bit."""
        if snapshot.seed != self._seed:
            raise ValueError(f"the snapshot was taken in the episode of seed {snapshot.seed}, not in this one "
                             f"(seed {self._seed}): its scene differs; reset(seed={snapshot.seed}) first")
        m, d = self.physics.model.ptr, self.physics.data.ptr
        mujoco.mj_setState(m, d, snapshot.physics, _STATE)
        mujoco.mj_forward(m, d)
        (self._steps, self._reward, self._max_reward, self.clipped_steps, self.clipped_arm_steps) = snapshot.counters

    def _checked_action(self, action: np.ndarray) -> np.ndarray:
        """The action as float64 [14], finite, clipped to the bounds (counting and logging clipping).

        `clipped_steps` counts the steps with any entry clipped, `clipped_arm_steps` those with an arm joint
        clipped: the demonstrations hold a gripper exactly at its bound (0 or 1) in most steps, so a policy
        that reproduces them saturates the grippers often, while an arm joint past its limit is a wrong action."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise DataError(
                f"action at step {self._steps} has shape {a.shape}; AlohaSim takes {ACTION_DIM} numbers "
                "[left 6 joints, left gripper, right 6 joints, right gripper]"
            )
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise DataError(
                f"action at step {self._steps} has NaN/inf at indices {bad.tolist()}; "
                "check the policy's inputs and its normalisation statistics"
            )
        clipped = np.clip(a, self._low, self._high)
        out = np.flatnonzero(clipped != a)
        if out.size:
            if self.clipped_steps == 0:
                logger.warning(
                    "%s seed %s step %d: action indices %s beyond the joint limits were clipped "
                    "(further clipping this episode is only counted in clipped_steps)",
                    self._task_name, self._seed, self._steps, out.tolist(),
                )
            self.clipped_steps += 1
            self.clipped_arm_steps += int(not set(out.tolist()) <= set(GRIPPER_INDICES))
        return clipped

    def _observation(self, raw: dict, render: bool) -> Observation:
        """An Observation from the task's state, with images only when `render`."""
        return Observation(
            qpos=np.asarray(raw["qpos"], dtype=np.float32), qvel=np.asarray(raw["qvel"], dtype=np.float32),
            images=self.render() if render else {}, reward=self._reward, step=self._steps,
        )

    def render(self, height: int | None = None, width: int | None = None) -> dict[str, np.ndarray]:
        """The configured cameras now, uint8 [H,W,3] each (default: the sim's height and width)."""
        renderer = self._renderer(height or self.height, width or self.width)
        images = {}
        for cam in self.cameras:
            renderer.update_scene(self.physics.data.ptr, camera=cam)
            images[cam] = renderer.render()
        return images

    def _renderer(self, height: int, width: int) -> mujoco.Renderer:
        """A cached offscreen renderer for one frame size (shadow map scaled to it as in gym-aloha)."""
        key = (height, width)
        if key not in self._renderers:
            m = self.physics.model.ptr
            quality, glob = m.vis.quality, m.vis.global_
            saved = quality.shadowsize
            glob.offwidth, glob.offheight = max(glob.offwidth, width), max(glob.offheight, height)
            quality.shadowsize = int(np.clip(2 ** np.ceil(np.log2(_SHADOW_TEXELS_PER_PIXEL * max(height, width))),
                                             1024, saved))
            try:
                self._renderers[key] = mujoco.Renderer(m, height=height, width=width)
            except mujoco.FatalError as err:
                raise gl_error(err) from err
            finally:
                quality.shadowsize = saved
        return self._renderers[key]

    def close(self) -> None:
        """Free the renderers' GL contexts."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def gl_error(err: Exception) -> ConfigError:
    """What to do when no offscreen GL context opens."""
    return ConfigError(f"cannot open an offscreen GL context for rendering ({err}; MUJOCO_GL="
                       f"{os.environ.get('MUJOCO_GL')!r}); set MUJOCO_GL=egl (or osmesa) before mujoco is first "
                       "imported, and install that GL library (libegl1, or libosmesa6)")


def check_rendering() -> None:
    """Open and free a tiny offscreen GL context: the error now rather than at a run's first render."""
    try:
        context = mujoco.GLContext(8, 8)
        context.make_current()
        context.free()
    except Exception as err:  # noqa: BLE001 - mujoco raises FatalError or RuntimeError by backend
        raise gl_error(err) from err


def _action_bounds(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """Per action entry: `jnt_range` of the joint its actuator drives, [0, 1] for the normalised grippers."""
    arm_actuators = [*range(0, 6), *range(8, 14)]
    ranges = m.jnt_range[m.actuator_trnid[arm_actuators, 0]]
    low, high = np.zeros(ACTION_DIM), np.ones(ACTION_DIM)
    arm = [i for i in range(ACTION_DIM) if i not in GRIPPER_INDICES]
    low[arm], high[arm] = ranges[:, 0], ranges[:, 1]
    return low, high


def _weld_of_mocap(m: mujoco.MjModel, side: int) -> int:
    """The weld constraint that ties mocap body `side` to its gripper."""
    mocap_body = int(np.flatnonzero(m.body_mocapid == side)[0])
    return int(np.flatnonzero((m.eq_type == mujoco.mjtEq.mjEQ_WELD) & (m.eq_obj1id == mocap_body))[0])


class EndEffectorSim(_RewardTracking):
    """gym-aloha's mocap variant of a task: both grippers follow mocap poses (for planning experts)."""

    def __init__(self, task: str) -> None:
        self._task_name = check_task(task)
        xml, task_cls = _END_EFFECTOR[task]
        self.physics = dm_mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
        self._task = task_cls()
        self._env = _environment(self.physics, self._task)
        self._welds = [_weld_of_mocap(self.physics.model.ptr, side) for side in (0, 1)]
        self._reward = self._max_reward = 0

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode with gym-aloha's seeded object pose; returns that pose."""
        self._task.object_pose = object_pose(self._task_name, seed)
        self._env.reset()
        self._reward = self._max_reward = 0
        return self._task.object_pose.copy()

    def mocap_pose(self, side: int) -> np.ndarray:
        """Current mocap pose [7] (xyz + wxyz) of arm `side` (0 left, 1 right)."""
        return np.concatenate([self.physics.data.mocap_pos[side], self.physics.data.mocap_quat[side]])

    def tool_pose(self, side: int) -> np.ndarray:
        """The mocap pose [7] that arm `side`'s weld would hold exactly now: where its gripper really is."""
        m, d = self.physics.model.ptr, self.physics.data.ptr
        weld = self._welds[side]
        gripper = m.eq_obj2id[weld]
        rel_pos, rel_quat = m.eq_data[weld, 3:6], m.eq_data[weld, 6:10]
        inverse, quat, rot = np.zeros(4), np.zeros(4), np.zeros(9)
        mujoco.mju_negQuat(inverse, rel_quat)
        mujoco.mju_mulQuat(quat, d.xquat[gripper], inverse)
        mujoco.mju_quat2Mat(rot, quat)
        return np.concatenate([d.xpos[gripper] - rot.reshape(3, 3) @ rel_pos, quat])

    def step(self, action: np.ndarray) -> None:
        """One DT step toward [left xyz, wxyz, gripper, right xyz, wxyz, gripper] (grippers normalised)."""
        timestep = self._env.step(np.asarray(action, dtype=np.float64))
        self._record_reward(timestep.reward)

    @property
    def qpos(self) -> np.ndarray:
        """Joint positions [14] as the joint task reports them (grippers normalised)."""
        return self._task.get_qpos(self.physics).astype(np.float32)

    @property
    def gripper_command(self) -> np.ndarray:
        """The commanded gripper openings [left, right], normalised as joint actions."""
        ctrl = self.physics.data.ctrl
        return normalize_puppet_gripper_position(np.array([ctrl[0], ctrl[2]])).astype(np.float32)
