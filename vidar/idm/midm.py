"""The masked inverse dynamics model (MIDM): a U-Net mask selects the pixels a ResNet regresses from.

m = (1 + tanh(U(x))) / 2 in [0,1]^{HxW}; the regressor sees Round(m) * x, where x is the frame in
[-1,1] (so a masked pixel is 0, the mean colour). Round uses a straight-through estimator: the
forward pass uses the hard mask, the backward pass the soft mask's gradient. The loss adds
`mask_weight` * mean(m) to the Huber term on normalised actions (paper: lambda = 3e-3).

`mask_stride` > 1 runs the U-Net on the frame average-pooled by that factor and upsamples its
logits bilinearly to H x W: the mask stays full size, the U-Net costs about 1/stride^2 (the
full-resolution levels dominate its time; bench/bench_idm.py measures both).
"""

from __future__ import annotations

import math

import timm
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vidar.errors import ConfigError
from vidar.idm.base import IDMOutput, InverseDynamics
from vidar.idm.resnet import DEPTHS


def _norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with up to 8 groups (independent of the batch size, unlike BatchNorm)."""
    return nn.GroupNorm(math.gcd(channels, 8), channels)


class _ConvBlock(nn.Sequential):
    """Two 3x3 convolutions, each followed by GroupNorm and SiLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), _norm(cout), nn.SiLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), _norm(cout), nn.SiLU(inplace=True),
        )


class MaskUNet(nn.Module):
    """U-Net with `levels` down/up levels: frames [B,3,H,W] -> mask logits [B,1,H,W] at any H, W.

    Inputs are zero-padded (0 = the mean colour) to a multiple of 2**levels and the logits cropped
    back, so nothing depends on the first input's size. Level i has width * 2**min(i, 4) channels.
    """

    def __init__(self, width: int = 32, levels: int = 5, in_channels: int = 3, open_bias: float = 1.0) -> None:
        super().__init__()
        if width < 1 or levels < 1:
            raise ConfigError(
                f"idm.params.width={width} and idm.params.levels={levels} must be positive integers (paper: 5 levels)"
            )
        self.levels = levels
        channels = [width * 2 ** min(i, 4) for i in range(levels + 1)]
        self.stem = _ConvBlock(in_channels, channels[0])
        self.down = nn.ModuleList(_ConvBlock(channels[i], channels[i + 1]) for i in range(levels))
        self.up = nn.ModuleList(_ConvBlock(channels[i + 1] + channels[i], channels[i]) for i in range(levels))
        self.head = nn.Conv2d(channels[0], 1, 1)
        nn.init.constant_(self.head.bias, open_bias)

    def forward(self, x: Tensor) -> Tensor:
        """Mask logits [B,1,H,W] for inputs [B,C,H,W] of any size."""
        height, width = x.shape[-2:]
        multiple = 2**self.levels
        pad_h, pad_w = -height % multiple, -width % multiple
        h = self.stem(F.pad(x, (0, pad_w, 0, pad_h)))
        skips = []
        for block in self.down:
            skips.append(h)
            h = block(F.max_pool2d(h, 2))
        for block, skip in zip(reversed(self.up), reversed(skips)):
            h = F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            h = block(torch.cat([h, skip], dim=1))
        return self.head(h)[..., :height, :width]


def straight_through_round(soft: Tensor) -> Tensor:
    """Round(soft) in the forward pass, the identity's gradient (that of `soft`) in the backward pass."""
    return soft + (soft.round() - soft).detach()


class MaskedIDM(InverseDynamics):
    """MIDM: U-Net mask (`width`, `levels`) + timm ResNet-`depth` regressor on the hard-masked frame.

    `aux` holds `mask` (the soft mask [B,1,H,W]) and `hard_mask` (its rounding). The mask network's
    output bias starts at `open_bias`, so most pixels start visible (m near (1 + tanh(open_bias)) / 2)
    and the mask term closes what the actions do not need.
    """

    def __init__(
        self,
        width: int = 32,
        levels: int = 5,
        depth: int = 18,
        action_dim: int = 14,
        mask_weight: float = 3e-3,
        open_bias: float = 1.0,
        mask_stride: int = 1,
    ) -> None:
        super().__init__(action_dim)
        if depth not in DEPTHS:
            raise ConfigError(
                f"idm.params.depth={depth} is not a ResNet depth; choose one of {', '.join(map(str, DEPTHS))} "
                "(paper: 50)"
            )
        if mask_weight < 0:
            raise ConfigError(f"idm.mask_weight={mask_weight} must be >= 0 (paper: 3e-3)")
        if int(mask_stride) < 1:
            raise ConfigError(f"idm.params.mask_stride={mask_stride} must be a positive integer (1: full resolution)")
        self.depth, self.mask_weight, self.mask_stride = depth, float(mask_weight), int(mask_stride)
        self.mask_net = MaskUNet(width=width, levels=levels, open_bias=open_bias)
        self.regressor = timm.create_model(f"resnet{depth}", pretrained=False, num_classes=action_dim)

    def forward(self, frames: Tensor) -> IDMOutput:
        """Frames [B,3,H,W] in [-1,1] -> normalised actions, with the soft and hard masks in aux."""
        self.check_frames(frames)
        soft = (1 + torch.tanh(self.mask_logits(frames))) / 2
        hard = straight_through_round(soft)
        actions = self.regressor(hard * frames)
        return IDMOutput(actions=actions, aux={"mask": soft, "hard_mask": hard})

    def mask_logits(self, frames: Tensor) -> Tensor:
        """U-Net logits [B,1,H,W], computed at 1/mask_stride of the frame's size and upsampled when stride > 1."""
        if self.mask_stride == 1:
            return self.mask_net(frames)
        small = F.avg_pool2d(frames, self.mask_stride, ceil_mode=True)
        return F.interpolate(self.mask_net(small), size=frames.shape[-2:], mode="bilinear", align_corners=False)

    def loss(self, output: IDMOutput, target_actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Huber on normalised actions + mask_weight * mean soft mask; logs both terms and the open fraction."""
        huber, terms = super().loss(output, target_actions)
        mask_mean = output.aux["mask"].mean()
        terms["mask"] = mask_mean.detach()
        terms["hard_mask"] = output.aux["hard_mask"].detach().mean()
        return huber + self.mask_weight * mask_mean, terms
