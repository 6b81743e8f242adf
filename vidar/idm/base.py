"""The public interface of inverse dynamics models (IDMs): one frame in, one action out.

Plugins register a subclass of `InverseDynamics` under the entry-point group `vidar.idms`, e.g.

    [project.entry-points."vidar.idms"]
    my_idm = "my_package.idm:MyIDM"

and `idm=my_idm` selects it. The class is constructed with the keyword arguments of its Hydra
node `idm.params` and must take `action_dim`. vidar then only relies on what this module defines:
`forward` (normalised actions plus auxiliary outputs), `loss`, `predict` and `normalizer`, whose
statistics are buffers and therefore travel in the checkpoint.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vidar.errors import ConfigError, DataError
from vidar.idm.normalization import ActionNormalizer

#: inference precisions of `InverseDynamics.predict`
PRECISIONS = ("32", "bf16")


@dataclass
class IDMOutput:
    """What an IDM returns: normalised actions [B, A] and auxiliary tensors (e.g. a mask [B,1,H,W])."""

    actions: Tensor
    aux: dict[str, Tensor] = field(default_factory=dict)


class InverseDynamics(nn.Module, ABC):
    """Base class of every IDM: frames [B,3,H,W] in [-1,1] -> actions [B, action_dim].

    Subclasses implement `forward`, returning actions in the normaliser's z-space; `predict`
    turns them into real units. The default `loss` is SmoothL1 (Huber, beta `huber_beta`) on
    normalised actions; models with auxiliary terms (such as a mask penalty) extend it and
    return each term in the dict so it is logged.
    """

    huber_beta: float = 1.0

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.normalizer = ActionNormalizer(action_dim)

    @abstractmethod
    def forward(self, frames: Tensor) -> IDMOutput:
        """Frames [B,3,H,W] in [-1,1] -> IDMOutput with normalised actions [B, action_dim]."""

    def loss(self, output: IDMOutput, target_actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Scalar training loss against real-unit target actions [B, A], and its named terms."""
        target = self.normalizer.normalize(target_actions.to(output.actions.dtype))
        huber = F.smooth_l1_loss(output.actions, target, beta=self.huber_beta)
        return huber, {"huber": huber.detach()}

    @torch.no_grad()
    def predict(self, frames: Tensor, precision: str = "32") -> Tensor:
        """Real-unit float32 actions [B, action_dim] for frames [B,3,H,W] in [-1,1], computed in eval mode.

        Frames go through the network in channels-last layout (faster convolutions on CPU and GPU);
        `precision="bf16"` runs it under bfloat16 autocast (about 2-3x faster again on CPUs with AMX,
        see bench/bench_idm.py), the de-normalisation staying in float32.
        """
        if precision not in PRECISIONS:
            raise ConfigError(f"IDM inference precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        was_training = self.training
        self.eval()
        try:
            frames = frames.contiguous(memory_format=torch.channels_last)
            # no weight-cast cache: each weight is cast once per forward anyway, and with the cache on, bf16
            # predictions came out NaN after other models had been trained in the same process (torch 2.14, CPU)
            bf16 = precision == "bf16"
            with torch.autocast(frames.device.type, dtype=torch.bfloat16, enabled=bf16, cache_enabled=False):
                actions = self(frames).actions
            return self.normalizer.denormalize(actions.float())
        finally:
            self.train(was_training)

    @staticmethod
    def check_frames(frames: Tensor) -> None:
        """Raise DataError unless `frames` is a float tensor [B,3,H,W]."""
        if frames.ndim != 4 or frames.shape[1] != 3 or not frames.is_floating_point():
            raise DataError(
                f"an IDM takes float frames [B,3,H,W] in [-1,1], got {frames.dtype} {tuple(frames.shape)}; "
                "convert uint8 HWC images with `x.permute(0,3,1,2).float() / 127.5 - 1`"
            )
