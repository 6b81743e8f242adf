"""`replay`: judge an IDM alone, on the expert's recorded frames standing in for imagined video."""

from __future__ import annotations

import copy
import logging
from typing import TYPE_CHECKING

import numpy as np
from omegaconf import DictConfig

from vidar import rendering
from vidar.embodiment import EmbodimentSpec, get_embodiment
from vidar.errors import ConfigError
from vidar.policies.base import ChunkedPlan, Policy
from vidar.policies.frames import FrameDecoder, to_control_rate
from vidar.protocol import EpisodeContext, Observation

if TYPE_CHECKING:
    from vidar.idm.base import InverseDynamics

log = logging.getLogger(__name__)


class ReplayPolicy:
    """The expert's recorded frames through the IDM; the IDM's actions run.

    At reset the expert episode of the context's seed is recorded (cameras rendered at `camera_height` x
    `camera_width`, the size the IDM's training episodes were recorded at; every `frame_stride`-th step
    kept, i.e. at 50/frame_stride Hz), its views are aggregated into Vidar's unified observation at
    `height` x `width` (the IDM's input size) and the IDM predicts one action per frame, interpolated to
    50 Hz. `imagined_frames()` returns the recorded frames, held between their steps.
    """

    def __init__(
        self,
        model: InverseDynamics,
        height: int,
        width: int,
        frame_stride: int = 1,
        chunk: int | None = 100,
        camera_height: int = rendering.HEIGHT,
        camera_width: int = rendering.WIDTH,
        embodiment: str | EmbodimentSpec = "aloha",
        batch_size: int = 64,
        precision: str = "32",
    ) -> None:
        from vidar.data.observation import layout

        if int(frame_stride) < 1:
            raise ConfigError(f"policy.frame_stride must be a positive integer, got {frame_stride}")
        self.model = model
        self.decoder = FrameDecoder(model, batch_size, precision)
        self.spec = self.embodiment = get_embodiment(embodiment)
        self.height, self.width = int(height), int(width)
        layout(self.spec, self.height, self.width)  # checks that the size fits the embodiment
        self.camera_height, self.camera_width = int(camera_height), int(camera_width)
        self.frame_stride = int(frame_stride)
        self._plan = ChunkedPlan(chunk)
        self._frames = np.zeros((0, self.height, self.width, 3), dtype=np.uint8)

    def reset(self, context: EpisodeContext) -> None:
        """Record the expert's episode for this seed, and turn its frames into an action plan at the control rate."""
        from vidar.data.observation import aggregate
        from vidar.sim.experts import record_expert_episode

        episode, success = record_expert_episode(
            context.task, context.seed, split=context.split, height=self.camera_height, width=self.camera_width,
            frame_stride=self.frame_stride, instruction=context.instruction or None,
        )
        if not success:
            log.warning("the expert itself fails on %s seed %d; replaying its frames anyway",
                        context.task, context.seed)
        self._frames = aggregate(episode.views, self.spec, self.height, self.width)
        actions = self.predict(self._frames)
        times = np.arange(len(actions)) * self.frame_stride / self.spec.control_hz  # the simulator's steps
        self._plan.start(to_control_rate(actions, times, self.spec.control_hz))

    def predict(self, frames: np.ndarray) -> np.ndarray:
        """The IDM's real-unit actions float32 [T, 14] for aggregated uint8 frames [T, H, W, 3]."""
        return self.decoder(frames).numpy()

    def fork(self) -> ReplayPolicy:
        """Another episode stream (one per robot `vidar serve` answers) sharing this one's IDM, not copying it."""
        clone = copy.copy(self)
        clone._plan = ChunkedPlan(self._plan.chunk)
        clone._frames = np.zeros((0, self.height, self.width, 3), dtype=np.uint8)
        return clone

    @property
    def chunk_steps(self) -> int | None:
        """Steps per act() (None: the whole trajectory at once)."""
        return self._plan.chunk

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next `chunk` steps of the IDM's plan."""
        return self._plan.next_chunk()

    def imagined_frames(self) -> np.ndarray:
        """The replayed frames, one per simulator step (each recorded frame held for frame_stride steps)."""
        return np.repeat(self._frames, self.frame_stride, axis=0)


def build(node: DictConfig) -> Policy:
    """policy=replay policy.run=RUN: the run's IDM, its input size and its episodes' camera size."""
    from vidar.data.sources import camera_size
    from vidar.runs import load_idm, run_embodiment

    if not node.get("run"):
        raise ConfigError("policy=replay needs policy.run=RUN, the folder of a training run with "
                          "idm/weights.safetensors")
    model, train_cfg = load_idm(node.run, node.get("device"))
    camera = (node.get("camera_height"), node.get("camera_width"))
    if not all(camera):
        camera = camera_size(train_cfg.data)
    return ReplayPolicy(
        model, height=node.get("height") or train_cfg.data.height, width=node.get("width") or train_cfg.data.width,
        frame_stride=node.get("frame_stride", 1), chunk=node.get("chunk", 100),
        camera_height=camera[0], camera_width=camera[1],
        embodiment=run_embodiment(node.run, train_cfg), precision=str(node.get("precision", "32")),
    )
