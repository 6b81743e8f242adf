"""What a request to `vidar serve` holds, in openpi's ALOHA convention, and how it becomes a vidar observation.

A request is a msgpack map:
- `images`: {camera name: uint8 [H, W, 3] or [3, H, W]}; names are mapped to the embodiment's cameras
  by `serve.cameras` (openpi's `cam_high`, `cam_left_wrist`, `cam_right_wrist` by default); cameras the
  map does not name are ignored; frames of any size are resized to `serve.camera_height x camera_width`
  when those are set (the policy's own aggregation resizes them otherwise);
- `state`: [14] joint positions (ALOHA layout), finite;
- `prompt`: the instruction (optional when `serve.prompt` gives a default);
- optional `episode`: {task, seed, split, instruction} or `reset: true`, which start a new episode (the
  policy's `reset`) before acting; openpi-client sends neither, so its connection is one episode that
  starts at the first request;
- optional `request_id`, echoed in the reply so a client can tell a late reply from the one it awaits.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vidar.embodiment import EmbodimentSpec
from vidar.data.observation import resize
from vidar.errors import VidarError
from vidar.policies.base import ACTION_DIM, EpisodeContext

if TYPE_CHECKING:
    from vidar.sim.env import Observation

OPENPI_CAMERAS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}
EPISODE_KEYS = ("task", "seed", "split", "instruction")


class BadRequest(VidarError):
    """A request the server cannot act on; its message is sent back to the client."""


@dataclass(frozen=True)
class Request:
    """One decoded request: the observation, the instruction, a new episode's context if it starts one."""

    observation: Observation
    instruction: str
    episode: EpisodeContext | None
    request_id: Any = None


class RequestReader:
    """Checks a decoded message and turns it into a `Request` (BadRequest names whatever is wrong)."""

    def __init__(
        self,
        spec: EmbodimentSpec,
        cameras: Mapping[str, str | None] | None = None,
        camera_size: tuple[int, int] | None = None,
        prompt: str | None = None,
        default_episode: EpisodeContext | None = None,
        require_all_cameras: bool = True,
    ) -> None:
        cameras = dict(OPENPI_CAMERAS if cameras is None else cameras)
        self.cameras = {str(wire): spec.camera(str(name)).name for wire, name in cameras.items() if name}
        if not self.cameras:
            raise BadRequest("serve.cameras maps no camera; name at least one, e.g. {cam_high: top}")
        self.camera_size = None if camera_size is None else (int(camera_size[0]), int(camera_size[1]))
        self.prompt = prompt or None
        self.default_episode = default_episode or EpisodeContext("", 0)
        self.require_all_cameras = bool(require_all_cameras)

    def read(self, message: Any) -> Request:
        """The request in a decoded message."""
        from vidar.sim.env import Observation

        if not isinstance(message, Mapping):
            raise BadRequest(f"a request must be a map with `images`, `state` and `prompt`, got {type(message).__name__}")
        images = self.images(message.get("images"))
        state = self.state(message.get("state"))
        instruction = message.get("prompt", self.prompt)
        if instruction is None:
            raise BadRequest("missing key `prompt` (the instruction, a string); the server has no default (serve.prompt)")
        if not isinstance(instruction, str) or not instruction.strip():
            raise BadRequest(f"`prompt` must be a non-empty string, got {instruction!r:.80}")
        episode = self.episode(message)
        observation = Observation(qpos=state, qvel=np.zeros_like(state), images=images)
        return Request(observation, instruction, episode, message.get("request_id"))

    def images(self, images: Any) -> dict[str, np.ndarray]:
        """{vidar camera: uint8 [H, W, 3]} from the message's `images` map."""
        if images is None:
            raise BadRequest(f"missing key `images` (a map of camera name to uint8 image, cameras "
                             f"{', '.join(self.cameras)})")
        if not isinstance(images, Mapping) or not images:
            raise BadRequest(f"`images` must be a non-empty map of camera name to uint8 image, got {images!r:.80}")
        out = {}
        for wire, name in self.cameras.items():
            if wire not in images:
                if self.require_all_cameras:
                    raise BadRequest(f"`images` has no camera `{wire}`; the server expects "
                                     f"{', '.join(self.cameras)} (serve.cameras maps names to the robot's views)")
                continue
            out[name] = self.image(wire, images[wire])
        return out

    def image(self, wire: str, image: Any) -> np.ndarray:
        """One camera frame as uint8 [H, W, 3] (HWC or CHW accepted), resized to the camera size if one is set."""
        if not isinstance(image, np.ndarray):
            raise BadRequest(f"images.{wire} must be a numpy array (uint8 [H, W, 3] or [3, H, W]), "
                             f"got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise BadRequest(f"images.{wire} must be uint8 (0..255), got {image.dtype}")
        if image.ndim != 3:
            raise BadRequest(f"images.{wire} must be [H, W, 3] or [3, H, W] RGB, got shape {list(image.shape)}"
                             + (" (no channel axis: a gray image?)" if image.ndim == 2 else ""))
        if image.shape[-1] != 3:
            if image.shape[0] != 3:
                raise BadRequest(f"images.{wire} must have 3 (RGB) channels, got shape {list(image.shape)}")
            image = image.transpose(1, 2, 0)
        if min(image.shape[:2]) < 2:
            raise BadRequest(f"images.{wire} is {image.shape[0]}x{image.shape[1]} pixels; send a real frame")
        image = np.ascontiguousarray(image)
        if self.camera_size is not None:
            image = resize(image, *self.camera_size)
        return image

    @staticmethod
    def state(state: Any) -> np.ndarray:
        """The joint positions as float32 [14]."""
        if state is None:
            raise BadRequest(f"missing key `state` (joint positions, float [{ACTION_DIM}])")
        try:
            array = np.asarray(state) if isinstance(state, (list, tuple, np.ndarray)) else None
        except ValueError:  # ragged nested lists
            array = None
        if array is None or array.dtype.kind not in "iuf":
            raise BadRequest(f"`state` must be a numeric array [{ACTION_DIM}], got "
                             f"{type(state).__name__}{'' if array is None else ' of ' + str(array.dtype)}")
        if array.shape != (ACTION_DIM,):
            raise BadRequest(f"`state` must have shape [{ACTION_DIM}] (ALOHA joint positions), got {list(array.shape)}")
        if not np.isfinite(array).all():
            raise BadRequest(f"`state` holds NaN or inf at index {int(np.flatnonzero(~np.isfinite(array))[0])}")
        return array.astype(np.float32)

    def episode(self, message: Mapping) -> EpisodeContext | None:
        """The new episode's context when the message starts one (`episode` map or `reset: true`)."""
        episode = message.get("episode")
        if episode is None:
            return self.default_episode if message.get("reset") else None
        if not isinstance(episode, Mapping):
            raise BadRequest(f"`episode` must be a map with any of {', '.join(EPISODE_KEYS)}, got {episode!r:.80}")
        unknown = sorted(set(map(str, episode)) - set(EPISODE_KEYS))
        if unknown:
            raise BadRequest(f"`episode` has unknown keys {', '.join(unknown)}; it takes {', '.join(EPISODE_KEYS)}")
        base = self.default_episode
        try:
            return EpisodeContext(task=str(episode.get("task", base.task)), seed=int(episode.get("seed", base.seed)),
                                  split=str(episode.get("split", base.split)),
                                  instruction=str(episode.get("instruction", base.instruction)))
        except (TypeError, ValueError) as exc:
            raise BadRequest(f"`episode.seed` must be an integer, got {episode.get('seed')!r:.40}") from exc
