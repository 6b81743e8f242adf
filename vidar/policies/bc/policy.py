"""`bc`: the direct visuomotor baseline, observation -> action chunk, with no video model between (what the
paper's claim is measured against: the same demonstrations, the same training minutes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from vidar.data.observation import unified_frame
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.policies.bc.model import ActionChunker, load_action_chunker
from vidar.policies.frames import module_device, to_control_rate
from vidar.protocol import EpisodeContext, Observation

WEIGHTS = "bc/weights.safetensors"
"""Where a run keeps its bc model (`train target=bc`)."""


class BCPolicy:
    """The unified frame of the cameras and the joint state through an ActionChunker; its chunk, at the
    demonstrations' stored rate (the model's `fps`), interpolated to the control rate, and the first `execute_steps` control steps run
    before it looks again (receding horizon; None: half the chunk)."""

    def __init__(self, model: ActionChunker, height: int, width: int, embodiment: EmbodimentSpec,
                 execute_steps: int | None = None) -> None:
        self.model, self.height, self.width, self.fps = model, int(height), int(width), model.fps
        self.embodiment = embodiment
        span = int(round((model.chunk - 1) * embodiment.control_hz / self.fps)) + 1
        self.execute_steps = int(execute_steps) if execute_steps else max(span // 2, 1)
        if not 1 <= self.execute_steps <= span:
            raise ConfigError(f"policy.execute_steps must be between 1 and the chunk's {span} control steps, "
                              f"got {execute_steps}")
        self.chunk_steps = self.execute_steps

    def reset(self, context: EpisodeContext) -> None:
        """Nothing is kept between chunks: each one is planned from the observation alone."""

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        device = module_device(self.model)
        frame = unified_frame(observation.images, self.embodiment, self.height, self.width)[None].to(device)
        state = torch.as_tensor(np.asarray(observation.qpos, dtype=np.float32))[None].to(device)
        chunk = self.model.predict(frame, state)[0].cpu().numpy()
        times = np.arange(len(chunk)) / self.fps
        return to_control_rate(chunk, times, self.embodiment.control_hz)[: self.execute_steps]


def build(node: DictConfig) -> BCPolicy:
    """policy=bc policy.run=RUN: the run's bc model (bc/weights.safetensors), its frame size and its robot."""
    from vidar.runs import read_config, resolve_device, run_embodiment

    if not node.get("run"):
        raise ConfigError("policy=bc needs policy.run=RUN, a run trained with `python -m vidar train target=bc`")
    run = Path(str(node.run)).expanduser()
    cfg = read_config(run, "policy.run")
    model = load_action_chunker(run / WEIGHTS).to(resolve_device(node.get("device"))).eval()
    spec = run_embodiment(run, cfg)
    return BCPolicy(model, cfg.data.height, cfg.data.width, embodiment=spec, execute_steps=node.get("execute_steps"))
