"""A task-progress model: one unified frame -> how far through its demonstration it is (0 at the first frame,
1 at the last), trained on the target demonstrations by `train`'s progress stage (`reranker=progress`).

The `progress` reranker (`vidar.rerank.progress`) scores imagined clips with it. The targets need nothing
but the demonstrations (frame t of a T-step episode is t / (T - 1)), so any embodiment with demonstrations
gets one. A weights file records the model's width, so `load_progress_model` rebuilds it from the file alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn

from vidar.errors import ConfigError
from vidar.training.frame_models import FrameModelModule

NAME = "progress"
"""The model's name in its weights' identity."""


class ProgressModel(nn.Module):
    """A small CNN: frames [B, 3, H, W] in [-1, 1] -> progress [B] in [0, 1].

    Four stride-2 convolutions (width, 2 width, 4 width, 4 width channels), global average pooling and a
    linear head through a sigmoid; about 60 k parameters at width 16.
    """

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        if width < 1:
            raise ConfigError(f"the progress model's width must be a positive int, got {width}")
        self.width = int(width)
        channels = [3, width, 2 * width, 4 * width, 4 * width]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(1, c_out), nn.GELU()]
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(channels[-1], 1)

    def forward(self, frames: Tensor) -> Tensor:
        return torch.sigmoid(self.head(self.features(frames).mean(dim=(2, 3))).squeeze(1))

    @property
    def identity(self) -> dict[str, str]:
        """What its weights belong to (`vidar.checkpoints`)."""
        return progress_identity(self.width)


def progress_identity(width: int) -> dict[str, str]:
    """The identity of a progress model's weights: its name and width."""
    return {"name": NAME, "params": json.dumps({"width": int(width)}, sort_keys=True)}


class ProgressModule(FrameModelModule):
    """Trains a ProgressModel on batches with `frame` [B, 3, H, W] and `progress` [B] (FrameDataset's), with an
    L1 loss, AdamW and a linear warm-up; validation logs `progress/val_l1`."""

    what = "progress model"
    train_metric = "progress/train_l1"

    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        return (self.model(batch["frame"]) - batch["progress"].float()).abs().mean()

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        self.log("progress/val_l1", self.loss(batch), add_dataloader_idx=False)



def load_progress_model(path: str | Path) -> ProgressModel:
    """The progress model saved in `path` (a stage's weights.safetensors), in eval mode on the CPU."""
    return ProgressModule.load(path, NAME, ProgressModel, "train one with `python -m vidar train target=progress "
                               "reranker=progress hydra.run.dir=RUN` (or target=all), or give reranker.params.model=FILE")
