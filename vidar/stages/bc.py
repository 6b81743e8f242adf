"""The direct visuomotor baseline's stage (`target=bc`): an ActionChunker trained on the target demonstrations'
frames, joint states and the action chunks that follow them, into RUN/bc/weights.safetensors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vidar.data.sources import target_episodes
from vidar.embodiment import EmbodimentSpec
from vidar.policies.bc.model import ActionChunker, ActionChunkerModule
from vidar.stages import FrameStage, StageResult, run_stage
from vidar.training.settings import TrainSettings


class BCTraining(FrameStage):
    """The bc stage (settings: the `bc` node)."""

    name = "bc"

    def build_model(self) -> ActionChunker:
        s, spec = self.settings, self.spec
        fps = float(target_episodes(self.run.data)[0].meta()["fps"])  # the stored rate a chunk's rows are spaced at
        return ActionChunker(spec.action_dim, spec.state_dim, fps=fps, chunk=s.chunk, dim=s.dim, heads=s.heads,
                             layers=s.layers, width=s.width)

    def build_module(self, model: ActionChunker) -> ActionChunkerModule:
        s = self.settings
        return ActionChunkerModule(model, lr=s.lr, warmup_steps=s.warmup_steps, weight_decay=s.weight_decay)

    def frame_options(self) -> dict[str, Any]:
        return {"action_chunk": self.settings.chunk}


def train_bc(run: TrainSettings, run_dir: Path, spec: EmbodimentSpec) -> StageResult:
    """Train (or skip, or resume) the bc baseline."""
    return run_stage(BCTraining(run, run.bc, spec), run_dir / BCTraining.name)
