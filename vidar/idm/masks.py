"""What a masked IDM (MIDM) lets through: the binary mask, its coverage, and pictures of it."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor
from torchvision.utils import save_image


def hard_mask(aux: dict[str, Tensor]) -> Tensor:
    """The binary mask [B,1,H,W] the regressor saw: aux's `hard_mask`, else its rounded soft `mask`."""
    return aux["hard_mask"] if "hard_mask" in aux else aux["mask"].round()


def mask_panel(frames: Tensor, aux: dict[str, Tensor]) -> Tensor:
    """Images [3N,3,H,W] in [0,1]: for each frame, the input, its soft mask, and the hard-masked input."""
    n = frames.shape[0]
    frames = frames.detach().float().cpu()
    mask = aux["mask"][:n].detach().float().cpu()
    hard = hard_mask(aux)[:n].detach().float().cpu()
    pixels, masked = (frames + 1) / 2, (hard * frames + 1) / 2
    rows = torch.stack([pixels, mask.expand_as(pixels), masked], dim=1)
    return rows.flatten(0, 1).clamp(0, 1)


def save_mask_panel(rows: Tensor, path: Path) -> Path:
    """Write a `mask_panel` as a PNG grid, one frame (input | mask | masked input) per row."""
    path.parent.mkdir(parents=True, exist_ok=True)
    save_image(rows, path, nrow=3, padding=1, pad_value=1.0)
    return path
