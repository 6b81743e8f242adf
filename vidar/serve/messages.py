"""What a request to `vidar serve` holds, in openpi's ALOHA convention, and how it becomes a vidar observation.

A request is a msgpack map:
- `images`: {camera name: uint8 [H, W, 3] or [3, H, W]}; names are mapped to the policy embodiment's
  cameras by `serve.cameras`, by default the client embodiment's camera names (and aliases) in order
  (openpi's `cam_high`, `cam_left_wrist`, `cam_right_wrist` for ALOHA); cameras the map does not name
  are ignored; frames of any size are resized to `serve.camera_height x camera_width` when those are set
  (the policy's own aggregation resizes them otherwise);
- `state`: [state_dim] joint positions of the client's embodiment (14 for ALOHA), finite, converted to the
  policy's space by the client embodiment (`state_to_model`; identity unless it is another robot's convention);
- `prompt`: the instruction (optional when `serve.prompt` gives a default);
- optional `episode`: {task, seed, split, instruction} or `reset: true`, which start a new episode (the
  policy's `reset`) before acting; openpi-client sends neither, so its connection is one episode that
  starts at the first request;
- optional `request_id`, echoed in the reply so a client can tell a late reply from the one it awaits.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from vidar.data.observation import resize
from vidar.embodiment import SIMULATOR, EmbodimentSpec
from vidar.errors import ConfigError, VidarError
from vidar.protocol import EpisodeContext, Observation

MAX_PROMPT_CHARS = 2000
"""The longest instruction a request may carry (the paper's prompts are a few hundred characters)."""
SEED_RANGE = (0, 2**31 - 1)
"""Scene seeds a request may name (what numpy's and MuJoCo's seeding take)."""

OPENPI_CAMERAS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}
EPISODE_KEYS = ("task", "seed", "split", "instruction")


def default_cameras(client: EmbodimentSpec, spec: EmbodimentSpec) -> dict[Any, str]:
    """{wire names: policy view}: the client's i-th camera (its name and aliases; openpi's names for the
    simulator's ALOHA) feeds the policy's i-th view."""
    out: dict[Any, str] = {}
    for cam, view in zip(client.cameras, spec.cameras):
        openpi = [w for w, v in OPENPI_CAMERAS.items() if v == cam.name] if client.name == SIMULATOR else []
        out[tuple(dict.fromkeys([*openpi, cam.name, *cam.aliases]))] = view.name
    return out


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
        client: EmbodimentSpec | None = None,
    ) -> None:
        self.spec, self.client = spec, client or spec
        if self.client.model_space is not None and self.client.model_space != spec.name:
            raise ConfigError(f"serve.embodiment {self.client.name!r} converts to and from {self.client.model_space!r}'s "
                              f"space, but the policy acts for {spec.name!r}; serve a run of {self.client.model_space!r} "
                              "or leave serve.embodiment=null")
        if self.client.model_space is None and self.client.state_dim != spec.state_dim:
            raise ConfigError(f"serve.embodiment {self.client.name!r} sends {self.client.state_dim} state entries but "
                              f"the policy's embodiment {spec.name!r} has {spec.state_dim}; serve a run of that robot")
        views = {}  # view -> accepted wire names, preferred first
        for wire, name in (default_cameras(self.client, spec) if cameras is None else dict(cameras)).items():
            if name:
                views.setdefault(spec.camera(str(name)).name, []).extend([str(wire)] if isinstance(wire, str) else wire)
        self.views = {view: tuple(dict.fromkeys(names)) for view, names in views.items()}
        if not self.views:
            raise BadRequest("serve.cameras maps no camera; name at least one, e.g. {cam_high: top}")
        self.cameras = {names[0]: view for view, names in self.views.items()}
        """The camera names clients are told to send ({wire name: policy view})."""
        self.camera_size = None if camera_size is None else (int(camera_size[0]), int(camera_size[1]))
        self.prompt = prompt or None
        self.default_episode = default_episode or EpisodeContext("", 0)
        self.require_all_cameras = bool(require_all_cameras)

    def read(self, message: Any) -> Request:
        """The request in a decoded message."""
        if not isinstance(message, Mapping):
            raise BadRequest(f"a request must be a map with `images`, `state` and `prompt`, got {type(message).__name__}")
        images = self.images(message.get("images"))
        state = self.state(message.get("state"))
        instruction = message.get("prompt", self.prompt)
        if instruction is None:
            raise BadRequest("missing key `prompt` (the instruction, a string); the server has no default (serve.prompt)")
        if not isinstance(instruction, str) or not instruction.strip():
            raise BadRequest(f"`prompt` must be a non-empty string, got {instruction!r:.80}")
        if len(instruction) > MAX_PROMPT_CHARS:
            raise BadRequest(f"`prompt` has {len(instruction)} characters; the server takes at most {MAX_PROMPT_CHARS}")
        episode = self.episode(message)
        state = np.asarray(self.client.state_to_model(state), dtype=np.float32)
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
        for view, names in self.views.items():
            wire = next((name for name in names if name in images), None)
            if wire is None:
                if self.require_all_cameras:
                    raise BadRequest(f"`images` has no camera `{names[0]}`; the server expects "
                                     f"{', '.join(self.cameras)} (serve.cameras maps names to the robot's views)")
                continue
            out[view] = self.image(wire, images[wire])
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

    def state(self, state: Any) -> np.ndarray:
        """The joint positions as float32 [state_dim] of the client's embodiment."""
        dim, name = self.client.state_dim, self.client.name
        if state is None:
            raise BadRequest(f"missing key `state` (joint positions, float [{dim}])")
        try:
            array = np.asarray(state) if isinstance(state, (list, tuple, np.ndarray)) else None
        except ValueError:  # ragged nested lists
            array = None
        if array is None or array.dtype.kind not in "iuf":
            raise BadRequest(f"`state` must be a numeric array [{dim}], got "
                             f"{type(state).__name__}{'' if array is None else ' of ' + str(array.dtype)}")
        if array.shape != (dim,):
            raise BadRequest(f"`state` must have shape [{dim}] ({name}'s joint positions), got {list(array.shape)}")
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
        seed = episode.get("seed", base.seed)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not SEED_RANGE[0] <= seed <= SEED_RANGE[1]:
            raise BadRequest(f"`episode.seed` must be an integer in [{SEED_RANGE[0]}, {SEED_RANGE[1]}], "
                             f"got {seed!r:.40}")
        texts = {key: episode.get(key, getattr(base, key)) for key in ("task", "split", "instruction")}
        for key, value in texts.items():
            if not isinstance(value, str) or len(value) > MAX_PROMPT_CHARS:
                raise BadRequest(f"`episode.{key}` must be a string of at most {MAX_PROMPT_CHARS} characters, "
                                 f"got {value!r:.40}")
        return EpisodeContext(seed=int(seed), **texts)
