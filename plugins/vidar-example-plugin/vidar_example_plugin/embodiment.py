"""A robot the plugin adds: a single SO-101 arm with a fixed front camera and a wrist camera, at 30 Hz."""

from vidar.embodiment import CameraSpec, EmbodimentSpec

SO101 = EmbodimentSpec(
    name="so101",
    robot="so101",
    cameras=(
        CameraSpec("front", "a fixed front camera", movable=False, aliases=("observation.images.front",)),
        CameraSpec("wrist", "a movable wrist camera", movable=True, aliases=("observation.images.wrist",)),
    ),
    action_names=("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"),
    # LeRobot's so101 follower reports joints in degrees (range -100..100) and the gripper 0..100
    gripper_range=100.0,
    joint_tolerance=3.4,  # the paper's 0.06 rad, in degrees
    control_hz=30.0,
)
