"""Embodiment specs: a robot, its cameras and the layout of its action vector."""

from __future__ import annotations

from dataclasses import dataclass

from vidar.errors import DataError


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
    """A robot: its name, the name used in prompts, its cameras (first = top view) and actions."""

    name: str
    robot: str
    cameras: tuple[CameraSpec, ...]
    action_names: tuple[str, ...]
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()

    @property
    def action_dim(self) -> int:
        """Number of entries in one action vector."""
        return len(self.action_names)

    @property
    def gripper_indices(self) -> tuple[int, ...]:
        """Indices of the gripper entries of the action vector."""
        return tuple(i for i, n in enumerate(self.action_names) if n.endswith("gripper"))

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


_ALOHA_ARM = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")

ALOHA = EmbodimentSpec(
    name="aloha",
    robot="aloha",
    cameras=(
        CameraSpec("top", "a fixed rear camera", movable=False, aliases=("cam_high",)),
        CameraSpec("left_wrist", "a movable left arm camera", movable=True, aliases=("cam_left_wrist",)),
        CameraSpec("right_wrist", "a movable right arm camera", movable=True, aliases=("cam_right_wrist",)),
    ),
    action_names=tuple(f"{side}_{joint}" for side in ("left", "right") for joint in _ALOHA_ARM),
    # the ViperX 300s joint ranges of gym-aloha's MJCF (AlohaSim.action_low/high; a test keeps them equal)
    action_low=(-3.1416, -1.85, -1.7628, -3.1416, -1.8675, -3.1416, 0.0) * 2,
    action_high=(3.1416, 1.2566, 1.6057, 3.1416, 2.234, 3.1416, 1.0) * 2,
)

EMBODIMENTS: dict[str, EmbodimentSpec] = {ALOHA.name: ALOHA}


def get_embodiment(name: str) -> EmbodimentSpec:
    """The registered embodiment called `name`; an unknown name lists the known ones."""
    try:
        return EMBODIMENTS[name]
    except KeyError:
        raise DataError(
            f"unknown embodiment {name!r}; known embodiments: {', '.join(sorted(EMBODIMENTS))} "
            "(set data.embodiment or the file's `embodiment` attribute)"
        ) from None
