"""How far imagined frames are from the real ones: per-frame L1 and PSNR of generated frames."""

from __future__ import annotations

import torch
from torch import Tensor


def imagined_frame_error(real: Tensor, imagined: Tensor) -> dict[str, list[float]]:
    """Per generated frame (the conditioning frame 0 is left out), averaged over the clips of a batch.

    `real` and `imagined` are [B, T, 3, H, W] in the model's range [-1, 1]; L1 is in units of the full
    range (0-1), PSNR in dB with peak 1 (a frame equal to the real one counts as 100 dB).
    """
    if real.shape != imagined.shape or real.ndim != 5:
        raise ValueError(f"real and imagined clips must both be [B, T, 3, H, W], got {tuple(real.shape)} "
                         f"and {tuple(imagined.shape)}")
    diff = (imagined[:, 1:].float() - real[:, 1:].float()) / 2
    l1 = diff.abs().mean(dim=(2, 3, 4))  # [B, T-1]
    mse = diff.pow(2).mean(dim=(2, 3, 4))
    psnr = (-10 * torch.log10(mse.clamp_min(1e-10))).clamp_max(100.0)
    return {"l1": l1.mean(0).tolist(), "psnr": psnr.mean(0).tolist()}
