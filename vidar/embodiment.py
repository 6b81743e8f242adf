"""Embodiments: a robot, its cameras, the layout of its state and action vectors, and its control rate.

The video model G knows no actions, so it trains on any robot's episodes; each source's prompt and
unified frame come from its own `EmbodimentSpec`. The IDM and the policies use the target's spec for the
size and meaning of an action. Specs come from three places:

* built-ins: `aloha` (the simulator's: gym-aloha's ViperX pair, grippers 0 closed .. 1 open) and
  `aloha_real` (a real ALOHA as openpi's runtime sends and expects it, converted to and from the
  simulator's space, see `RealAlohaSpec`), registered through vidar's own entry points;
* plugins: any package's entry point in the group `vidar.embodiments` naming an `EmbodimentSpec` (or a
  function of no arguments returning one);
* data: `from_lerobot_info` reads one from a LeRobot dataset's `meta/info.json` (robot type, feature
  names in every form the hub uses, fps, camera keys).

This module sits at the bottom of the package (it imports only `vidar.errors` and, when a name is looked
up, `vidar.registry`), so data, the simulator, policies and the server all use it.
"""

from __future__ import annotations

import functools
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from vidar.errors import DataError

log = logging.getLogger(__name__)

VIEWS = 3
"""Views the unified frame holds: the first camera on top, the next two side by side below (the paper's)."""

JOINT_TOLERANCE, GRIPPER_TOLERANCE = 0.06, 0.6
"""The paper's IDM criterion: every joint within 0.06, every gripper within 0.6 of its 0..1 range."""


@dataclass(frozen=True)
class CameraSpec:
    """One camera: its name in episode files, its role in the prompt, and whether it moves."""

    name: str
    role: str
    movable: bool
    aliases: tuple[str, ...] = ()

    def matches(self, key: str) -> bool:
        """Whether an image dataset named `key` holds this camera."""
        return key == self.name or key in self.aliases


@dataclass(frozen=True)
class EmbodimentSpec:
    """A robot: names (registry name, prompt text), cameras (first = top view), state and action layouts.

    `action_low` / `action_high` are the joint limits where known (empty when not); grippers are the
    action entries whose name contains `gripper` unless `grippers` (indices) is given; `gripper_range` is
    the span of a gripper's values (the IDM's gripper tolerance, 0.6 of it, scales with it).
    """

    name: str
    robot: str
    cameras: tuple[CameraSpec, ...]
    action_names: tuple[str, ...]
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    state_names: tuple[str, ...] | None = None
    control_hz: float = 50.0
    grippers: tuple[int, ...] | None = None
    gripper_range: float = 1.0
    joint_tolerance: float = JOINT_TOLERANCE
    """The IDM criterion's largest joint error, in the joints' units (0.06 rad in the paper; e.g. 3.4 in degrees)."""
    source: str = "builtin"
    """Where the spec comes from: builtin, a plugin's distribution, or the dataset it was read from."""

    def __post_init__(self) -> None:
        if len(set(self.action_names)) != len(self.action_names):
            raise DataError(f"embodiment {self.name!r} names an action entry twice: {list(self.action_names)}")
        if self.action_low and not (len(self.action_low) == len(self.action_high) == len(self.action_names)):
            raise DataError(f"embodiment {self.name!r}: action_low / action_high need one value per action entry "
                            f"({len(self.action_names)})")
        if not self.cameras:
            raise DataError(f"embodiment {self.name!r} has no camera; the video model needs at least one")
        if len(self.cameras) > VIEWS:
            raise DataError(f"embodiment {self.name!r} has {len(self.cameras)} cameras but the unified frame holds "
                            f"{VIEWS} views; keep the {VIEWS} that matter (top view first)")
        if not float(self.control_hz) > 0:
            raise DataError(f"embodiment {self.name!r}: control_hz must be positive, got {self.control_hz}")
        bad = [i for i in self.grippers or () if not 0 <= i < len(self.action_names)]
        if bad:
            raise DataError(f"embodiment {self.name!r}: gripper indices {bad} fall outside its "
                            f"{len(self.action_names)} action entries")

    @property
    def action_dim(self) -> int:
        """Number of entries in one action vector."""
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        """Number of entries in one state (joint position) vector."""
        return len(self.state_names) if self.state_names is not None else self.action_dim

    @property
    def gripper_indices(self) -> tuple[int, ...]:
        """Indices of the gripper entries of the action vector."""
        if self.grippers is not None:
            return tuple(self.grippers)
        return tuple(i for i, n in enumerate(self.action_names) if "gripper" in n.lower())

    @property
    def tolerances(self) -> np.ndarray:
        """Per action entry, the largest error the IDM criterion accepts (joints 0.06, grippers 0.6 x range)."""
        tol = np.full(self.action_dim, float(self.joint_tolerance))
        tol[list(self.gripper_indices)] = GRIPPER_TOLERANCE * float(self.gripper_range)
        return tol

    @property
    def action_limits(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """(low, high) of every action entry (joint limits; grippers 0..1), or None when the spec has none."""
        if not self.action_low:
            return None
        return self.action_low, self.action_high

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Camera names in layout order."""
        return tuple(c.name for c in self.cameras)

    def camera(self, name: str) -> CameraSpec:
        """The camera called `name` (or with `name` as an alias)."""
        for cam in self.cameras:
            if cam.matches(name):
                return cam
        raise DataError(
            f"embodiment {self.name!r} has no camera {name!r}; "
            f"its cameras are: {', '.join(self.camera_names)}"
        )

    def described(self, robot: str | None = None, roles: Mapping[str, str] | None = None) -> EmbodimentSpec:
        """This spec with another robot text and camera roles for the prompt (a data source's overrides)."""
        roles = dict(roles or {})
        unknown = sorted(set(roles) - set(self.camera_names))
        if unknown:
            raise DataError(f"camera roles are given for {unknown}, which embodiment {self.name!r} does not have; "
                            f"its cameras are: {', '.join(self.camera_names)}")
        if not robot and not roles:
            return self
        cameras = tuple(replace(c, role=str(roles[c.name])) if c.name in roles else c for c in self.cameras)
        return replace(self, robot=str(robot or self.robot), cameras=cameras)

    # --- conventions of a client that speaks another space (see RealAlohaSpec) ----------------------------

    model_space: str | None = field(default=None, init=False)
    """The embodiment whose space `state_to_model` / `actions_from_model` convert to (None: this one's own)."""

    def state_to_model(self, state: np.ndarray) -> np.ndarray:
        """A state as this robot sends it -> the model's space (identity unless the spec converts)."""
        return state

    def actions_from_model(self, actions: np.ndarray) -> np.ndarray:
        """Actions [n, A] in the model's space -> as this robot expects them (identity unless the spec converts)."""
        return actions

    # --- records ------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready record of the spec (a run keeps its target's in `embodiment.json`)."""
        record = asdict(self)
        record.pop("model_space", None)
        record["cameras"] = [asdict(c) for c in self.cameras]
        record["kind"] = type(self).__name__
        return record


def spec_from_dict(record: Mapping[str, Any]) -> EmbodimentSpec:
    """The spec `EmbodimentSpec.to_dict` wrote; a registered built-in kind comes back as its own class."""
    record = dict(record)
    kind = record.pop("kind", "EmbodimentSpec")
    try:
        cameras = tuple(CameraSpec(**{**c, "aliases": tuple(c.get("aliases") or ())}) for c in record.pop("cameras"))
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in record.items()}
        cls = RealAlohaSpec if kind == "RealAlohaSpec" else EmbodimentSpec
        return cls(cameras=cameras, **values)
    except (KeyError, TypeError) as exc:
        raise DataError(f"not an embodiment record ({type(exc).__name__}: {exc}); it was written by another "
                        "vidar version, retrain or write it with EmbodimentSpec.to_dict()") from None


# --- built-ins ------------------------------------------------------------------------------------------

_ALOHA_ARM = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
_ALOHA_CAMERAS = (
    CameraSpec("top", "a fixed rear camera", movable=False, aliases=("cam_high",)),
    CameraSpec("left_wrist", "a movable left arm camera", movable=True, aliases=("cam_left_wrist",)),
    CameraSpec("right_wrist", "a movable right arm camera", movable=True, aliases=("cam_right_wrist",)),
)

ALOHA = EmbodimentSpec(
    name="aloha",
    robot="aloha",
    cameras=_ALOHA_CAMERAS,
    action_names=tuple(f"{side}_{joint}" for side in ("left", "right") for joint in _ALOHA_ARM),
    # the ViperX 300s joint ranges of gym-aloha's MJCF (AlohaSim.action_low/high; a test keeps them equal)
    action_low=(-3.1416, -1.85, -1.7628, -3.1416, -1.8675, -3.1416, 0.0) * 2,
    action_high=(3.1416, 1.2566, 1.6057, 3.1416, 2.234, 3.1416, 1.0) * 2,
    control_hz=50.0,
)
"""The simulator's ALOHA: absolute joint positions, grippers as normalised finger positions 0..1."""

SIMULATOR = ALOHA.name
"""The embodiment the bundled MuJoCo simulator runs (evaluation, replay and held-out splits need it)."""

# openpi's ALOHA runtime constants (examples/aloha_real/constants.py) and the gripper geometry of its
# policy transforms (src/openpi/policies/aloha_policy.py): finger position in m, gripper joint in rad.
PUPPET_GRIPPER_POSITION = (0.01844, 0.05800)
PUPPET_GRIPPER_JOINT = (-0.6213, 1.4910)
GRIPPER_HORN_RADIUS, GRIPPER_ARM_LENGTH = 0.022, 0.036
GRIPPER_ANGLE = (0.5476, 1.6296)
"""openpi's angular gripper range (encoder counts 2405..3110 of 4096 about 2048, in rad)."""


def _scale(x: np.ndarray, low: float, high: float) -> np.ndarray:
    return (x - low) / (high - low)


def _unscale(x: np.ndarray, low: float, high: float) -> np.ndarray:
    return x * (high - low) + low


def gripper_position_to_joint(position: np.ndarray) -> np.ndarray:
    """Normalised finger position (0 closed .. 1 open) -> the real runtime's normalised gripper joint command.

    openpi's own chain for a model that holds the gripper where it is: the finger position through the
    horn-and-arm linkage to an angle (`_gripper_to_angular`), then that angle as the runtime's joint
    command (`_gripper_from_angular`, whose output the runtime unnormalises to -0.6213..1.4910 rad).
    """
    linear = _unscale(np.asarray(position, dtype=np.float64), *PUPPET_GRIPPER_POSITION)
    cosine = (GRIPPER_HORN_RADIUS**2 + linear**2 - GRIPPER_ARM_LENGTH**2) / (2 * GRIPPER_HORN_RADIUS * linear)
    angular = _scale(np.arcsin(np.clip(cosine, -1.0, 1.0)), *GRIPPER_ANGLE)
    return _scale(angular + GRIPPER_ANGLE[0], *PUPPET_GRIPPER_JOINT)


def gripper_joint_to_position(joint: np.ndarray) -> np.ndarray:
    """The inverse of `gripper_position_to_joint`, on the range the linkage reaches."""
    angular = _unscale(np.asarray(joint, dtype=np.float64), *PUPPET_GRIPPER_JOINT) - GRIPPER_ANGLE[0]
    angle = np.clip(_unscale(angular, *GRIPPER_ANGLE), -np.pi / 2, np.pi / 2)
    # solve horn^2 + lin^2 - arm^2 = 2 horn lin sin(angle) for the positive root lin
    b = -2 * GRIPPER_HORN_RADIUS * np.sin(angle)
    c = GRIPPER_HORN_RADIUS**2 - GRIPPER_ARM_LENGTH**2
    linear = (-b + np.sqrt(b * b - 4 * c)) / 2
    return _scale(linear, *PUPPET_GRIPPER_POSITION)


@dataclass(frozen=True)
class RealAlohaSpec(EmbodimentSpec):
    """A real ALOHA behind openpi's runtime (`examples/aloha_real`), served by a model of the simulator's space.

    The runtime sends `state` [14] as the robot reads it: joint angles in ALOHA's own convention (the one
    gym-aloha's model and ACT's recordings share) and each gripper as the normalised finger position
    (`PUPPET_GRIPPER_POSITION_NORMALIZE_FN`), which is the simulator's space already. It expects each
    action's gripper as a normalised gripper *joint* command (`PUPPET_GRIPPER_JOINT_UNNORMALIZE_FN`), so
    the grippers of the model's actions go through `gripper_position_to_joint`. openpi's joint sign flips
    (`_joint_flip_mask`: shoulder and elbow negated) map that convention to pi0's own training space inside
    its policy; a vidar model is trained in ALOHA's convention, so they do not apply between the two.
    """

    model_space: str | None = field(default=SIMULATOR, init=False)

    def state_to_model(self, state: np.ndarray) -> np.ndarray:
        return np.asarray(state, dtype=np.float32)

    def actions_from_model(self, actions: np.ndarray) -> np.ndarray:
        out = np.array(actions, dtype=np.float64, copy=True)
        grippers = list(self.gripper_indices)
        out[..., grippers] = gripper_position_to_joint(out[..., grippers])
        return out


ALOHA_REAL = RealAlohaSpec(
    name="aloha_real",
    robot="aloha",
    cameras=(
        CameraSpec("cam_high", "a fixed high camera", movable=False, aliases=("top",)),
        CameraSpec("cam_left_wrist", "a movable left arm camera", movable=True, aliases=("left_wrist",)),
        CameraSpec("cam_right_wrist", "a movable right arm camera", movable=True, aliases=("right_wrist",)),
    ),
    action_names=ALOHA.action_names,
    control_hz=50.0,
)
"""A real ALOHA's wire conventions (openpi's runtime: cameras cam_high / cam_*_wrist, 50 Hz)."""


# --- lookup ---------------------------------------------------------------------------------------------


def get_embodiment(name: str | EmbodimentSpec) -> EmbodimentSpec:
    """The spec called `name` (built-in or plugin; a spec is returned as it is); an unknown name lists the known."""
    if isinstance(name, EmbodimentSpec):
        return name
    return _registered(str(name))


@functools.lru_cache(maxsize=None)
def _registered(name: str) -> EmbodimentSpec:
    from vidar import registry
    from vidar.errors import PluginError

    try:
        entry = registry.get_entry("embodiment", name)
    except PluginError:
        known = ", ".join(registry.list_names("embodiment")) or "(none installed)"
        raise DataError(f"unknown embodiment {name!r}; known embodiments: {known} (set data.embodiment, a source's "
                        "`embodiment`, or the file's `embodiment` attribute; `auto` reads it from the data)") from None
    obj = registry.load("embodiment", name)
    spec = obj() if callable(obj) and not isinstance(obj, EmbodimentSpec) else obj
    if not isinstance(spec, EmbodimentSpec):
        raise PluginError(f"embodiment '{name}' from distribution '{entry.distribution}' is a {type(spec).__name__}, "
                          "not a vidar.embodiment.EmbodimentSpec")
    return spec if entry.distribution == "vidar" else replace(spec, source=entry.distribution)


def is_simulator(spec: EmbodimentSpec | str | None) -> bool:
    """Whether episodes and policies of `spec` can run in the bundled ALOHA simulator."""
    if spec is None:
        return False
    return get_embodiment(spec).name == SIMULATOR


# --- specs read from a LeRobot dataset ------------------------------------------------------------------

_FIXED_WORDS = ("high", "top", "front", "rear", "back", "overhead", "scene", "main", "base", "side", "low",
                "third", "exterior", "static", "agentview", "fixed")
_MOVABLE_WORDS = ("wrist", "hand", "gripper", "arm", "eye", "ego")
_TOP_PREFERENCE = ("high", "top", "overhead", "front", "head", "main", "scene", "agentview", "rear", "base", "exterior")


def flat_names(names: Any) -> list[str] | None:
    """A feature's `names` as a flat list: flat lists, {"motors": [...]} and nested [[...]] alike."""
    if names is None:
        return None
    if isinstance(names, Mapping):
        return [str(n) for group in names.values() for n in (flat_names(group) or [])]
    if isinstance(names, (list, tuple)):
        return [str(n) for item in names for n in (flat_names(item) if isinstance(item, (list, tuple, Mapping))
                                                    else [item])]
    return [str(names)]


def camera_role(name: str) -> tuple[str, bool]:
    """A prompt role ("a fixed high camera", "a movable left arm camera") and whether it moves, from a camera name."""
    words = [w for w in re.split(r"[^a-z0-9]+", name.lower()) if w and w not in ("cam", "camera", "image", "rgb",
                                                                                 "images", "observation", "color")]
    text = " ".join(words)
    side = next((s for s in ("left", "right") if s in words), None)
    if any(w in text for w in _MOVABLE_WORDS):
        return (f"a movable {side} arm camera" if side else "a movable wrist camera"), True
    if "head" in words:
        return "a head camera", False
    place = " ".join(w for w in words if w not in ("0", "1", "2")) or "scene"
    return f"a fixed {place} camera", False


def order_cameras(names: Sequence[str]) -> list[str]:
    """Cameras in unified-frame order: a fixed overview first, then wrist cameras (left before right), then the rest."""
    movable = [n for n in names if camera_role(n)[1]]
    fixed = [n for n in names if n not in movable]
    fixed.sort(key=lambda n: next((i for i, w in enumerate(_TOP_PREFERENCE) if w in n.lower()), len(_TOP_PREFERENCE)))
    movable.sort(key=lambda n: 0 if "left" in n.lower() else 1 if "right" in n.lower() else 2)
    top = fixed[:1] or movable[:1]
    rest = [n for n in movable + fixed if n not in top]
    return top + rest


def vector_names(info_path: str, key: str, feature: Mapping[str, Any]) -> tuple[str, ...]:
    """Names of a vector feature's entries (its `names`, else `key_0`, `key_1`, ...)."""
    size = 1
    for n in feature.get("shape") or [1]:
        size *= int(n)
    names = flat_names(feature.get("names"))
    if names is None or len(names) != size:
        if names is not None:
            log.info("%s: `%s` has %d names for %d entries; naming them %s_0 .. %s_%d", info_path, key, len(names),
                     size, key, key, size - 1)
        names = [f"{key.rsplit('.', 1)[-1]}_{i}" for i in range(size)]
    return tuple(names)


def from_lerobot_info(
    info: Mapping[str, Any],
    info_path: str = "meta/info.json",
    state_key: str | None = "observation.state",
    action_key: str | None = "action",
    camera_keys: Sequence[str] | None = None,
    prefix: str = "observation.images.",
) -> EmbodimentSpec:
    """The embodiment a LeRobot dataset describes: robot type, cameras (keys without `prefix`), state and
    action entries by name (or by index), fps as the control rate. A dataset without actions (video only)
    gets a spec without action entries: only the video model can train on it."""
    features = info.get("features") or {}
    robot = str(info.get("robot_type") or "robot")
    keys = list(camera_keys) if camera_keys is not None else [
        k for k, f in features.items() if isinstance(f, Mapping) and f.get("dtype") in ("video", "image")]
    views = [k.removeprefix(prefix) for k in keys]
    ordered = order_cameras(views)
    if len(ordered) > VIEWS:
        log.info("%s: %d cameras, the unified frame holds %d: using %s (not %s); map others with data.cameras",
                 info_path, len(ordered), VIEWS, ", ".join(ordered[:VIEWS]), ", ".join(ordered[VIEWS:]))
        ordered = ordered[:VIEWS]
    if not ordered:
        raise DataError(f"{info_path}: declares no camera (no feature of dtype video or image); vidar trains on "
                        "camera frames")
    cameras = tuple(CameraSpec(v, *camera_role(v), aliases=(prefix + v,)) for v in ordered)
    state = vector_names(info_path, state_key, features[state_key]) if state_key in features else None
    action = vector_names(info_path, action_key, features[action_key]) if action_key in features else None
    fps = float(info.get("fps") or 30.0)
    return EmbodimentSpec(
        name=f"lerobot:{robot}", robot=robot.replace("_", " "), cameras=cameras,
        action_names=action or (), state_names=state,
        control_hz=fps, source=str(info_path),
    )
