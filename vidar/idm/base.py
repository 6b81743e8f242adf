"""The public interface of inverse dynamics models (IDMs): one frame in, one action out.

Plugins register a subclass of `InverseDynamics` under the entry-point group `vidar.idms`, e.g.

    [project.entry-points."vidar.idms"]
    my_idm = "my_package.idm:MyIDM"

and `idm=my_idm` selects it. The class is constructed with the keyword arguments of its Hydra
node `idm.params` and must take `action_dim`. vidar then only relies on what this module defines:
`forward` (normalised actions plus auxiliary outputs), `loss`, `predict` / `infer` and `normalizer`, whose
statistics are buffers and therefore travel in the checkpoint.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vidar.errors import ConfigError, DataError, PluginError
from vidar.idm.normalization import ActionNormalizer
from vidar.registry import describe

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

    def checked(self, frames: Tensor, finite: bool = False) -> IDMOutput:
        """`self(frames)` held to the contract: an IDMOutput with actions [B, action_dim] (finite too, with
        `finite`); a violation is a PluginError naming the IDM and its distribution, not a broadcast loss or
        an IndexError later."""
        output = self(frames)
        if not isinstance(output, IDMOutput):
            raise PluginError(f"{describe(self, 'idm')}: forward() returned a {type(output).__name__}, not a "
                              "vidar.idm.base.IDMOutput")
        expected = (frames.shape[0], self.action_dim)
        if not isinstance(output.actions, Tensor) or tuple(output.actions.shape) != expected:
            got = tuple(output.actions.shape) if isinstance(output.actions, Tensor) else type(output.actions).__name__
            raise PluginError(f"{describe(self, 'idm')}: forward() returned actions of shape {got} for "
                              f"{frames.shape[0]} frames; it must return [batch, action_dim] = {list(expected)}")
        if finite and not torch.isfinite(output.actions).all():
            raise PluginError(f"{describe(self, 'idm')}: forward() returned NaN or infinite actions")
        return output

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
        return self.infer(frames, precision).actions

    @torch.no_grad()
    def infer(self, frames: Tensor, precision: str = "32") -> IDMOutput:
        """`predict`'s real-unit actions together with the model's auxiliary outputs (float32; e.g. MIDM's mask)."""
        if precision not in PRECISIONS:
            raise ConfigError(f"IDM inference precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        was_training = self.training
        self.eval()
        bf16 = precision == "bf16"
        convs = [m for m in self.modules() if isinstance(m, nn.Conv2d)] if bf16 and frames.device.type == "cpu" else []
        hooks = [conv.register_forward_hook(_thin_strided_conv_in_float32) for conv in convs]
        try:
            frames = frames.contiguous(memory_format=torch.channels_last)
            with torch.autocast(frames.device.type, dtype=torch.bfloat16, enabled=bf16):
                output = self.checked(frames, finite=True)
            return IDMOutput(actions=self.normalizer.denormalize(output.actions.float()),
                             aux={k: v.float() for k, v in output.aux.items()})
        finally:
            for hook in hooks:
                hook.remove()
            self.train(was_training)

    @staticmethod
    def check_frames(frames: Tensor) -> None:
        """Raise DataError unless `frames` is a float tensor [B,3,H,W]."""
        if frames.ndim != 4 or frames.shape[1] != 3 or not frames.is_floating_point():
            raise DataError(
                f"an IDM takes float frames [B,3,H,W] in [-1,1], got {frames.dtype} {tuple(frames.shape)}; "
                "convert uint8 HWC images with `x.permute(0,3,1,2).float() / 127.5 - 1`"
            )


def _thin_strided_conv_in_float32(conv: nn.Conv2d, args: tuple[Tensor, ...], output: Tensor) -> Tensor | None:
    """Forward hook: redo a bf16 CPU convolution in float32 where oneDNN computes it wrong.

    With torch 2.14 on CPU, oneDNN's bfloat16 convolution with a stride above 1 returns garbage
    (values near 1e37 or NaN, varying from call to call) when an output side is 1 pixel, e.g.
    ResNet's last stage on frames 32 pixels wide. Only such tiny layers are recomputed, so the cost
    is negligible; at the sim's 180x160 no layer qualifies. bench/check_bf16_conv.py lists the failing sizes.
    """
    if output.dtype != torch.bfloat16 or conv.stride == (1, 1) or min(output.shape[-2:]) > 1:
        return None
    bias = None if conv.bias is None else conv.bias.float()
    with torch.autocast("cpu", enabled=False):
        return conv._conv_forward(args[0].float(), conv.weight.float(), bias).to(torch.bfloat16)
