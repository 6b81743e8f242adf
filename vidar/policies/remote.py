"""`remote`: a policy that lives behind `vidar serve` (or any openpi-protocol server) on another machine.

`python -m vidar eval policy=remote policy.url=ws://HOST:8000` runs the MuJoCo ALOHA against the
server: the simulator stands in for the robot, over the wire a real robot uses. Each `reset` starts a
new episode on the server (the scene seed, task and split travel with the next request), so a served
`scripted` or `vidar` policy acts exactly as it would in process. Requests carry an id; a reply that
does not arrive within `timeout_s` closes the connection, so a late reply can never be taken for the
answer to the next request.
"""

from __future__ import annotations

import logging
import os
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from omegaconf import DictConfig

from vidar import wire
from vidar.embodiment import ALOHA
from vidar.errors import ConfigError, VidarError
from vidar.policies.base import Policy
from vidar.protocol import EpisodeContext, Observation

if TYPE_CHECKING:
    from websockets.sync.client import ClientConnection

log = logging.getLogger(__name__)

CAMERAS = {"top": "cam_high", "left_wrist": "cam_left_wrist", "right_wrist": "cam_right_wrist"}


class RemoteError(VidarError):
    """The server refused, failed or did not answer."""


class RemotePolicy:
    """Sends each observation to a policy server and returns the action chunk it replies with.

    It stands for the simulator's robot (`embodiment`: ALOHA), so the server must serve ALOHA actions.
    """

    embodiment = ALOHA

    def __init__(
        self,
        url: str,
        api_key_env: str | None = "VIDAR_API_KEY",
        cameras: dict[str, str] | None = None,
        image_layout: str = "hwc",
        timeout_s: float = 300.0,
        connect_timeout_s: float = 30.0,
        resume_on_reconnect: bool = False,
    ) -> None:
        if not url or not str(url).startswith(("ws://", "wss://")):
            raise ConfigError(f"policy=remote needs policy.url=ws://HOST:PORT (a `python -m vidar serve`), got {url!r}")
        if image_layout not in ("hwc", "chw"):
            raise ConfigError(f"policy.image_layout must be hwc or chw, got {image_layout!r}")
        self.url, self.api_key_env = str(url), api_key_env
        self.cameras = dict(CAMERAS if cameras is None else cameras)
        self.image_layout = image_layout
        self.timeout_s, self.connect_timeout_s = float(timeout_s), float(connect_timeout_s)
        self.resume_on_reconnect = bool(resume_on_reconnect)
        self.metadata: dict[str, Any] = {}
        self._connection: ClientConnection | None = None
        self._requests = 0
        self.context = EpisodeContext("", 0)
        self._new_episode = True
        self.chunks: list[dict[str, Any]] = []

    # --- the policy protocol -------------------------------------------------------------------

    def reset(self, context: EpisodeContext) -> None:
        """A new episode: its context travels with the next request, and the server resets its policy."""
        self.context, self._new_episode, self.chunks = context, True, []
        if self._connection is None:
            self.connect()

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The server's action chunk [n, 14] for this observation."""
        message: dict[str, Any] = {
            "images": {self.cameras[name]: self._image(image) for name, image in observation.images.items()
                       if name in self.cameras},
            "state": np.asarray(observation.qpos, dtype=np.float32),
            "prompt": instruction,
        }
        if self._new_episode:
            c = self.context
            message["episode"] = {"task": c.task, "seed": int(c.seed), "split": c.split,
                                  "instruction": c.instruction or instruction}
        start = time.perf_counter()
        reply = self.infer(message)
        self._new_episode = False
        actions = np.asarray(reply.get("actions"))
        if actions.ndim != 2 or actions.shape[1] != self.embodiment.action_dim:
            raise RemoteError(f"{self.url} replied with actions of shape {list(actions.shape)}, not "
                              f"[n, {self.embodiment.action_dim}]")
        self.chunks.append({"chunk": len(self.chunks), "round_trip_ms": round((time.perf_counter() - start) * 1000, 3),
                            **{k: v for k, v in reply.items() if k not in ("actions", "request_id")}})
        return actions

    def episode_info(self) -> dict[str, Any]:
        """The server's reply of every chunk (chosen candidate, scores, server timing) and the round trips."""
        return {"url": self.url, "server_policy": self.metadata.get("policy"), "chunks": self.chunks}

    @property
    def chunk_steps(self) -> int | None:
        """The server's chunk length (its metadata's `action_horizon`)."""
        return self.metadata.get("action_horizon")

    # --- the wire ------------------------------------------------------------------------------

    def connect(self) -> dict[str, Any]:
        """Open the connection and read the server's metadata."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        self.close()
        wire.hide_credentials()
        key = os.environ.get(self.api_key_env) if self.api_key_env else None
        headers = {"Authorization": f"Api-Key {key}"} if key else None
        try:
            self._connection = connect(self.url, compression=None, max_size=None, additional_headers=headers,
                                       open_timeout=self.connect_timeout_s)
            metadata = wire.unpack(self._connection.recv(timeout=self.connect_timeout_s))
        except ConnectionClosed as exc:
            self._connection = None
            raise RemoteError(f"{self.url} closed the connection: {_close_reason(exc)}") from None
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            self._connection = None
            raise RemoteError(f"cannot reach a policy server at {self.url} ({type(exc).__name__}: {exc}); start one "
                              "with `python -m vidar serve` and check policy.url") from None
        dim = self.embodiment.action_dim
        if not isinstance(metadata, dict) or metadata.get("action_dim", dim) != dim:
            raise RemoteError(f"{self.url} does not serve {self.embodiment.name!r} actions ({dim} per step); its "
                              f"metadata: {metadata!r:.200}")
        self.metadata = metadata
        self._new_episode = True  # a new connection is a new episode stream on the server
        return metadata

    def infer(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request and wait for its reply (openpi's `infer`); errors from the server are raised."""
        from websockets.exceptions import ConnectionClosed

        if self._connection is None:
            mid_episode = not self._new_episode and "episode" not in message
            self.connect()
            if mid_episode:  # the server keeps episodes per connection: a new one starts at its default otherwise
                if not self.resume_on_reconnect:
                    raise RemoteError(f"the connection to {self.url} was lost mid-episode (after {len(self.chunks)} "
                                      "chunks) and a new connection starts a new episode on the server; reset() to "
                                      "start one, or set policy.resume_on_reconnect=true to restart this episode's "
                                      "context there (fine for policies that plan from the observation alone)")
                c = self.context
                message = {**message, "episode": {"task": c.task, "seed": int(c.seed), "split": c.split,
                                                  "instruction": c.instruction or message.get("prompt", "")}}
                log.warning("remote policy: reconnected to %s mid-episode; the server restarts episode seed %d",
                            self.url, c.seed)
        self._requests += 1
        request_id = self._requests
        deadline = time.monotonic() + self.timeout_s
        try:
            self._connection.send(wire.pack({**message, "request_id": request_id}))
            while True:
                reply = self._connection.recv(timeout=max(deadline - time.monotonic(), 0.0))
                if isinstance(reply, str):
                    raise RemoteError(f"{self.url}: {reply}")
                decoded = wire.unpack(reply)
                if not isinstance(decoded, dict):
                    raise RemoteError(f"{self.url} replied with a {type(decoded).__name__}, not a map with `actions`")
                if decoded.get("request_id", request_id) == request_id:
                    return decoded
                log.warning("remote policy: dropped a reply to an earlier request (%s)", decoded.get("request_id"))
        except TimeoutError:
            self.close()  # a late reply must never answer the next request
            raise RemoteError(f"{self.url} did not answer within {self.timeout_s:g} s (policy.timeout_s)") from None
        except ConnectionClosed as exc:
            self._connection = None
            raise RemoteError(f"{self.url} closed the connection ({_close_reason(exc)})") from None

    def close(self) -> None:
        """Close the connection (the next request reconnects)."""
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def _image(self, image: np.ndarray) -> np.ndarray:
        image = np.ascontiguousarray(image, dtype=np.uint8)
        return np.ascontiguousarray(image.transpose(2, 0, 1)) if self.image_layout == "chw" else image


def _close_reason(closed: Exception) -> str:
    """The reason a websockets ConnectionClosed carries, if the peer gave one."""
    frame = getattr(closed, "rcvd", None)
    return frame.reason if frame is not None and frame.reason else "no reason given"


def build(node: DictConfig) -> Policy:
    """policy=remote policy.url=ws://HOST:PORT."""
    cameras = node.get("cameras")
    return RemotePolicy(
        url=node.get("url"), api_key_env=node.get("api_key_env", "VIDAR_API_KEY"),
        cameras=None if cameras is None else {str(k): str(v) for k, v in cameras.items()},
        image_layout=str(node.get("image_layout", "hwc")), timeout_s=node.get("timeout_s", 300.0),
        connect_timeout_s=node.get("connect_timeout_s", 30.0),
        resume_on_reconnect=bool(node.get("resume_on_reconnect", False)),
    )
