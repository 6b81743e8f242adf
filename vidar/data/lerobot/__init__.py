"""LeRobot's dataset format (codebase v2.0, v2.1 and v3.0), read and written with pyarrow and PyAV.

The `lerobot` package itself is not a dependency (its releases pin older torch and diffusers); this
package follows its documented layout (`layout`): `LeRobotFolder` reads a local dataset's episodes
as EpisodeRefs, `LeRobotWriter` writes v3.0.
"""

from vidar.data.lerobot.reader import LeRobotEpisode, LeRobotFolder

__all__ = ["LeRobotEpisode", "LeRobotFolder"]
