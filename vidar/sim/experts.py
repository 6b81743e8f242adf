"""Scripted experts in two passes, as ACT made its scripted data.

Pass one executes an end-effector waypoint plan for the sampled object pose in gym-aloha's mocap
task and records the joint positions the arms follow (grippers as their commanded opening). Pass two
replays that joint trajectory as actions in the joint-position task and records it, so the recorded
actions are exactly what the joint controller executes.

Two things make the plans reliable on gym-aloha's physics. Its mocap weld is soft and the joints have
large friction, so a gripper stalls centimetres short of its mocap: each arm's mocap command carries
an integral correction that puts the gripper's tool point on the waypoint. And the peg is held by a
fingertip pinch: during insertion the right arm steers the peg's tip along the socket's axis from the
simulated object poses; the joint replay then lands the tip a few millimetres off (its contacts differ
slightly), so the insertion's end-effector pass is run a second time aimed by the offset the replay of
the first one showed at the socket's mouth.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from vidar import rendering
from vidar.data.episode import Episode
from vidar.errors import ConfigError
from vidar.sim.env import CAMERAS, FPS, GRIPPER_INDICES, TASKS, AlohaSim, EndEffectorSim, check_task

logger = logging.getLogger(__name__)

EPISODE_STEPS = {"transfer_cube": 400, "insertion": 400}
OPEN, CLOSED = 1.0, 0.0
SERVO_GAIN = 0.1
SERVO_LIMIT = 0.05


@dataclass(frozen=True)
class Waypoint:
    """A tool-point target reached at step `t`: position, wxyz orientation and normalised gripper opening."""

    t: int
    xyz: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    gripper: float


Guide = Callable[[EndEffectorSim, int, list[np.ndarray]], list[np.ndarray]]


@dataclass
class Plan:
    """Waypoints of both arms, and an optional guide that may rewrite the targets from the simulated state."""

    left: list[Waypoint]
    right: list[Waypoint]
    guide: Guide | None = None


def _quat(axis: tuple[float, float, float], degrees: float) -> tuple[float, float, float, float]:
    """wxyz quaternion of a rotation by `degrees` about `axis`."""
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=np.float64), math.radians(degrees))
    return tuple(float(v) for v in q)


def _slerp(a: np.ndarray, b: np.ndarray, frac: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, the short way round."""
    dot = float(np.dot(a, b))
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + frac * (b - a)
    else:
        theta = math.acos(dot)
        q = (math.sin((1 - frac) * theta) * a + math.sin(frac * theta) * b) / math.sin(theta)
    return q / np.linalg.norm(q)


def interpolate(waypoints: list[Waypoint], t: int) -> np.ndarray:
    """The [xyz, wxyz, gripper] target at step `t`: xyz and gripper linear, orientation slerped."""
    first, last = waypoints[0], waypoints[-1]
    if t <= first.t:
        return np.array([*first.xyz, *first.quat, first.gripper])
    for a, b in zip(waypoints, waypoints[1:], strict=False):
        if t <= b.t:
            frac = (t - a.t) / max(b.t - a.t, 1)
            xyz = np.asarray(a.xyz) + frac * (np.asarray(b.xyz) - np.asarray(a.xyz))
            quat = _slerp(np.asarray(a.quat), np.asarray(b.quat), frac)
            return np.array([*xyz, *quat, a.gripper + frac * (b.gripper - a.gripper)])
    return np.array([*last.xyz, *last.quat, last.gripper])


def _start(pose: np.ndarray) -> Waypoint:
    """Step 0 at an arm's initial mocap pose [7], gripper closed as gym-aloha starts it."""
    return Waypoint(0, tuple(float(v) for v in pose[:3]), tuple(float(v) for v in pose[3:7]), CLOSED)


# Transfer: the right gripper, pitched 70 degrees down, pinches the cube across its y faces and lifts it
# to the middle; the left gripper, rolled 90 degrees so that it pinches the top and bottom faces, comes
# in level from the left until its tool point is just short of the cube's centre, closes, and the right
# one lets go and backs off.
_CUBE_PITCH, _TAKE_ROLL = 70.0, 90.0
_CUBE_GRASP_Z, _CUBE_MEET = 0.03, (0.0, 0.5, 0.22)
_TAKE_DEPTH = 0.005


def transfer_cube_plan(cube: np.ndarray, left0: np.ndarray, right0: np.ndarray) -> Plan:
    """Right arm picks the cube from above and lifts it to the middle; the left arm takes it over."""
    x, y = float(cube[0]), float(cube[1])
    pick = _quat((0, 1, 0), -_CUBE_PITCH)
    take = _quat((1, 0, 0), _TAKE_ROLL)
    meet = _CUBE_MEET
    grasp = (x, y, _CUBE_GRASP_Z)
    hold_left = (meet[0] - _TAKE_DEPTH, meet[1], meet[2])
    right = [
        _start(right0),
        Waypoint(90, (x, y, 0.14), pick, OPEN),
        Waypoint(130, grasp, pick, OPEN),
        Waypoint(150, grasp, pick, OPEN),
        Waypoint(170, grasp, pick, CLOSED),
        Waypoint(180, grasp, pick, CLOSED),
        Waypoint(240, meet, pick, CLOSED),
        Waypoint(320, meet, pick, CLOSED),
        Waypoint(340, meet, pick, OPEN),
        Waypoint(380, (meet[0] + 0.12, meet[1], meet[2] + 0.05), pick, OPEN),
    ]
    left = [
        _start(left0),
        Waypoint(200, (meet[0] - 0.15, meet[1], meet[2]), take, OPEN),
        Waypoint(270, hold_left, take, OPEN),
        Waypoint(290, hold_left, take, OPEN),
        Waypoint(310, hold_left, take, CLOSED),
        Waypoint(400, (meet[0] - 0.06, meet[1], meet[2]), take, CLOSED),
    ]
    return Plan(left, right)


# Insertion: each arm pinches its object 3 cm off-centre, on the side away from the other object, lifts
# it 10 cm and brings it to the middle with the peg's tip 4 cm out of the socket's mouth; the guide
# then pushes the tip along the socket's axis to 1 cm past the end of the pin inside.
_PICK_PITCH = 70.0
_PEG_GRIP, _SOCKET_GRIP = 0.03, -0.03
_PEG_GRASP_Z, _SOCKET_GRASP_Z = 0.025, 0.03
_PEG_REST_Z, _SOCKET_REST_Z = 0.01, 0.022
_MEET_Z, _MEET_LEFT_X, _MEET_PEG_X = 0.1, -0.1, 0.14
_PRE_GAP, _PUSH, _GUIDE_GAIN = 0.04, 0.01, 0.05
_PEG_SAG = 0.02  # how much lower the pinched peg's tip hangs than a rigid grasp would put it
# approach, descend, settle, close, lift, meet, start pushing, pushed in
_INSERT_TIMES = (100, 140, 155, 175, 225, 275, 300, 370)


class _PegGuide:
    """From the meeting on, steers the right arm so the peg's tip follows the socket's axis into it."""

    def __init__(self, aim: np.ndarray | None = None) -> None:
        self.aim = np.zeros(3) if aim is None else np.asarray(aim, dtype=np.float64)
        self._target: np.ndarray | None = None
        self._want: np.ndarray | None = None

    @staticmethod
    def tip(physics) -> np.ndarray:
        """World position of the peg's inserting end (the one toward the socket)."""
        half_length = float(physics.named.model.geom_size["red_peg"][0])
        return physics.named.data.xpos["peg"] - half_length * _x_axis(physics, "peg")

    @staticmethod
    def tip_in_socket(physics) -> np.ndarray:
        """The peg's inserting end in the socket's frame (x along the socket's axis, toward the peg)."""
        frame = physics.named.data.xmat["socket"].reshape(3, 3)
        return frame.T @ (_PegGuide.tip(physics) - physics.named.data.xpos["socket"])

    def __call__(self, sim: EndEffectorSim, t: int, targets: list[np.ndarray]) -> list[np.ndarray]:
        """Targets for step `t`: the right arm's position replaced by the steered one after the meeting."""
        meet, push, pushed = _INSERT_TIMES[5:]
        if t < meet:
            return targets
        p = sim.physics
        mouth = float(p.named.model.geom_size["socket-1"][0])
        pin_end = float(p.named.model.geom_size["pin"][0])
        frac = min(max((t - push) / (pushed - push), 0.0), 1.0)
        depth = mouth + _PRE_GAP + frac * (pin_end - _PUSH - mouth - _PRE_GAP)
        frame = p.named.data.xmat["socket"].reshape(3, 3)
        want = p.named.data.xpos["socket"] + depth * _x_axis(p, "socket") + frame @ self.aim
        tip = self.tip(p)
        if self._target is None:
            self._target, self._want = targets[1][:3].copy(), want
        self._target = self._target + (want - self._want) + _GUIDE_GAIN * np.clip(want - tip, -0.01, 0.01)
        self._want = want
        right = targets[1].copy()
        right[:3] = self._target
        return [targets[0], right]


def _x_axis(physics, body: str) -> np.ndarray:
    """A body's x axis in the world, signed to point toward +x."""
    axis = physics.named.data.xmat[body].reshape(3, 3)[:, 0].copy()
    return axis if axis[0] >= 0 else -axis


def insertion_plan(objects: np.ndarray, left0: np.ndarray, right0: np.ndarray, aim: np.ndarray | None = None) -> Plan:
    """Left arm grasps the socket, right arm the peg; both lift, meet in the middle and insert."""
    peg, socket = objects[:3], objects[7:10]
    left_pick, right_pick = _quat((0, 1, 0), _PICK_PITCH), _quat((0, 1, 0), -_PICK_PITCH)
    z_left = _MEET_Z
    z_right = z_left + (_PEG_GRASP_Z - _PEG_REST_Z) - (_SOCKET_GRASP_Z - _SOCKET_REST_Z) + _PEG_SAG
    meet_right = _MEET_LEFT_X - _SOCKET_GRIP + _MEET_PEG_X + _PEG_GRIP
    p_grasp = (float(peg[0]) + _PEG_GRIP, float(peg[1]), _PEG_GRASP_Z)
    s_grasp = (float(socket[0]) + _SOCKET_GRIP, float(socket[1]), _SOCKET_GRASP_Z)
    approach, descend, settle, close, lift, meet, push, _ = _INSERT_TIMES
    right = [
        _start(right0),
        Waypoint(approach, (p_grasp[0], p_grasp[1], 0.12), right_pick, OPEN),
        Waypoint(descend, p_grasp, right_pick, OPEN),
        Waypoint(settle, p_grasp, right_pick, OPEN),
        Waypoint(close, p_grasp, right_pick, CLOSED),
        Waypoint(lift, (p_grasp[0], p_grasp[1], z_right), right_pick, CLOSED),
        Waypoint(meet, (meet_right, 0.5, z_right), right_pick, CLOSED),
        Waypoint(push, (meet_right, 0.5, z_right), right_pick, CLOSED),
    ]
    left = [
        _start(left0),
        Waypoint(approach, (s_grasp[0], s_grasp[1], 0.12), left_pick, OPEN),
        Waypoint(descend, s_grasp, left_pick, OPEN),
        Waypoint(settle, s_grasp, left_pick, OPEN),
        Waypoint(close, s_grasp, left_pick, CLOSED),
        Waypoint(lift, (s_grasp[0], s_grasp[1], z_left), left_pick, CLOSED),
        Waypoint(meet, (_MEET_LEFT_X, 0.5, z_left), left_pick, CLOSED),
    ]
    return Plan(left, right, _PegGuide(aim))


class _Servo:
    """Integral correction of one arm's mocap position so its gripper's tool point reaches the target."""

    def __init__(self) -> None:
        self.offset = np.zeros(3)

    def command(self, target: np.ndarray) -> np.ndarray:
        """The [xyz, wxyz, gripper] mocap command for `target`."""
        return np.concatenate([target[:3] + self.offset, target[3:]])

    def update(self, target: np.ndarray, tool: np.ndarray) -> None:
        """Integrate the error between the target and where the tool point is."""
        self.offset = np.clip(self.offset + SERVO_GAIN * (target[:3] - tool[:3]), -SERVO_LIMIT, SERVO_LIMIT)


def _end_effector_pass(task: str, seed: int, aim: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Run the plan in the mocap task: joint actions [T,14] and, for insertion, the peg tip per step [T,3]."""
    sim = EndEffectorSim(task)
    pose = sim.reset(seed)
    if task == "insertion":
        plan = insertion_plan(pose, sim.mocap_pose(0), sim.mocap_pose(1), aim)
    else:
        plan = transfer_cube_plan(pose, sim.mocap_pose(0), sim.mocap_pose(1))
    servos = (_Servo(), _Servo())
    steps = EPISODE_STEPS[task]
    trajectory = np.empty((steps, 14), dtype=np.float32)
    tips = np.empty((steps, 3)) if task == "insertion" else None
    for t in range(steps):
        targets = [interpolate(plan.left, t), interpolate(plan.right, t)]
        if plan.guide is not None:
            targets = plan.guide(sim, t, targets)
        sim.step(np.concatenate([servo.command(target) for servo, target in zip(servos, targets, strict=True)]))
        for side, (servo, target) in enumerate(zip(servos, targets, strict=True)):
            servo.update(target, sim.tool_pose(side))
        trajectory[t] = sim.qpos
        trajectory[t, list(GRIPPER_INDICES)] = sim.gripper_command
        if tips is not None:
            tips[t] = _PegGuide.tip_in_socket(sim.physics)
    logger.debug("%s seed %d: end-effector pass reached reward %d", task, seed, sim.max_reward_reached)
    return trajectory, tips


def expert_joint_trajectory(task: str, seed: int) -> np.ndarray:
    """The expert's joint actions [T,14] for `task` and `seed`, from the end-effector pass (no rendering)."""
    trajectory, tips = _end_effector_pass(check_task(task), seed)
    if tips is None:
        return trajectory
    sim = AlohaSim(task, max_steps=len(trajectory))
    sim.reset(seed, render=False)
    replayed = np.empty_like(tips)
    for t, action in enumerate(trajectory):
        sim.step(action, render=False)
        replayed[t] = _PegGuide.tip_in_socket(sim.physics)
    window = slice(_INSERT_TIMES[6] - 10, _INSERT_TIMES[6])
    drift = replayed[window].mean(axis=0) - tips[window].mean(axis=0)
    drift[0] = 0.0
    return _end_effector_pass(task, seed, aim=-drift)[0]


def replay(task: str, seed: int, trajectory: np.ndarray, split: str = "clean") -> AlohaSim:
    """Pass two without rendering: step the joint task through `trajectory`; returns the finished sim."""
    sim = AlohaSim(task, split, max_steps=len(trajectory))
    sim.reset(seed, render=False)
    for action in trajectory:
        sim.step(action, render=False)
    return sim


def record_expert_episode(task: str, seed: int, split: str = "clean", height: int = rendering.HEIGHT, width: int = rendering.WIDTH,
                          frame_stride: int = 1, instruction: str | None = None) -> tuple[Episode, bool]:
    """Pass two: replay the expert in the joint task, keeping every `frame_stride`-th step; (episode, success)."""
    if frame_stride < 1:
        raise ConfigError(f"frame_stride must be a positive integer, got {frame_stride}")
    trajectory = expert_joint_trajectory(task, seed)
    sim = AlohaSim(task, split, height, width, cameras=CAMERAS, max_steps=len(trajectory))
    obs = sim.reset(seed, render=True)
    views: dict[str, list[np.ndarray]] = {cam: [] for cam in CAMERAS}
    qpos, qvel, actions = [], [], []
    for t, action in enumerate(trajectory):
        if t % frame_stride == 0:
            for cam in CAMERAS:
                views[cam].append(obs.images[cam])
            qpos.append(obs.qpos)
            qvel.append(obs.qvel)
            actions.append(action)
        obs = sim.step(action, render=(t + 1) % frame_stride == 0 and t + 1 < len(trajectory))
    sim.close()
    episode = Episode(
        views={cam: np.stack(frames) for cam, frames in views.items()},
        qpos=np.stack(qpos).astype(np.float32), action=np.stack(actions).astype(np.float32),
        instruction=TASKS[task] if instruction is None else instruction, embodiment="aloha",
        fps=FPS / frame_stride, qvel=np.stack(qvel).astype(np.float32),
    )
    return episode.validate(f"{task} expert seed {seed}"), sim.success
