"""A small ACT-style action-chunking transformer: the unified frame and the joint state -> the next C actions.

As ACT (Zhao et al., 2023) without its CVAE: a convolutional stem turns the frame into a grid of tokens,
the joint state is one more token, a transformer encoder mixes them, and C learned queries decode the chunk
through a transformer decoder. States and actions are z-scored with statistics fitted on the training data.
"""

from __future__ import annotations

import json

import torch
from torch import Tensor, nn

from vidar.backbones.tiny_dit import sincos_3d
from vidar.errors import ConfigError
from vidar.idm.normalization import ActionNormalizer
from vidar.training.frame_models import FrameModelModule

NAME = "bc"
"""The model's name in its weights' identity."""


class ActionChunker(nn.Module):
    """frames [B, 3, H, W] in [-1, 1] and states [B, state_dim] -> normalised actions [B, chunk, action_dim], one
    per stored step of the demonstrations (at `fps`, which the weights record)."""

    def __init__(self, action_dim: int, state_dim: int, fps: float, chunk: int = 20, dim: int = 128, heads: int = 4,
                 layers: int = 2, width: int = 32) -> None:
        super().__init__()
        if chunk < 1 or dim % heads:
            raise ConfigError(f"bc needs chunk >= 1 and dim divisible by heads, got chunk={chunk}, dim={dim}, "
                              f"heads={heads}")
        if not fps > 0:
            raise ConfigError(f"bc needs the demonstrations' positive frame rate, got {fps}")
        self.config = {"action_dim": int(action_dim), "state_dim": int(state_dim), "fps": float(fps), "chunk": int(chunk),
                       "dim": int(dim), "heads": int(heads), "layers": int(layers), "width": int(width)}
        self.chunk, self.dim, self.fps = int(chunk), int(dim), float(fps)
        channels = [3, width, 2 * width, 4 * width]
        stem: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            stem += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(1, c_out), nn.GELU()]
        stem.append(nn.Conv2d(channels[-1], dim, 1))
        self.stem = nn.Sequential(*stem)
        self.state = nn.Linear(state_dim, dim)
        self.encoder = nn.TransformerEncoder(nn.TransformerEncoderLayer(
            dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True), layers, enable_nested_tensor=False)
        self.queries = nn.Parameter(torch.randn(chunk, dim) * 0.02)
        self.decoder = nn.TransformerDecoder(nn.TransformerDecoderLayer(
            dim, heads, 4 * dim, dropout=0.0, batch_first=True, norm_first=True), layers)
        self.head = nn.Linear(dim, action_dim)
        self.action_norm = ActionNormalizer(action_dim)
        self.state_norm = ActionNormalizer(state_dim)

    @property
    def identity(self) -> dict[str, str]:
        """What its weights belong to (`vidar.checkpoints`)."""
        return {"name": NAME, "params": json.dumps(self.config, sort_keys=True)}

    def forward(self, frames: Tensor, states: Tensor) -> Tensor:
        grid = self.stem(frames)  # [B, dim, h, w]
        b, _, h, w = grid.shape
        tokens = grid.flatten(2).transpose(1, 2) + sincos_3d(1, h, w, self.dim, grid.device).to(grid.dtype)[None]
        memory = self.encoder(torch.cat([self.state(self.state_norm.normalize(states))[:, None], tokens], dim=1))
        return self.head(self.decoder(self.queries.expand(b, -1, -1), memory))

    @torch.no_grad()
    def predict(self, frames: Tensor, states: Tensor) -> Tensor:
        """Real-unit action chunks [B, chunk, action_dim]."""
        return self.action_norm.denormalize(self(frames, states))


class ActionChunkerModule(FrameModelModule):
    """Trains an ActionChunker on FrameDataset items with `action_chunk` (frame, qpos, actions, actions_valid):
    L1 on the z-scored actions of the valid rows (ACT's reconstruction loss); validation logs `bc/val_l1` in real
    units. The normalisers are fitted on the training data at the start of fit."""

    what = "bc policy"
    train_metric = "bc/train_l1"

    def on_fit_start(self) -> None:
        if self.model.action_norm.is_fitted:
            return
        datamodule = self.trainer.datamodule
        self.model.action_norm.fit(datamodule.train_actions())
        self.model.state_norm.fit(datamodule.train_states())

    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        predicted = self.model(batch["frame"], batch["qpos"].float())
        error = (predicted - self.model.action_norm.normalize(batch["actions"].float())).abs().mean(dim=2)
        valid = batch["actions_valid"].float()
        return (error * valid).sum() / valid.sum().clamp_min(1)

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        predicted = self.model.predict(batch["frame"], batch["qpos"].float())
        error = (predicted - batch["actions"].float()).abs().mean(dim=2)
        valid = batch["actions_valid"].float()
        self.log("bc/val_l1", (error * valid).sum() / valid.sum().clamp_min(1), add_dataloader_idx=False)


def load_action_chunker(path) -> ActionChunker:
    """The bc policy's model saved in `path` (RUN/bc/weights.safetensors), in eval mode."""
    return ActionChunkerModule.load(path, NAME, ActionChunker, "train one with `python -m vidar train target=bc "
                                    "hydra.run.dir=RUN`, or point policy.run at a run that has bc/")
