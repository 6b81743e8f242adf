"""Learning-rate schedules as LambdaLR multipliers."""

from __future__ import annotations

import math
from collections.abc import Callable


def warmup_constant(warmup_steps: int) -> Callable[[int], float]:
    """Linear warm-up from 0 to 1 over `warmup_steps`, then constant (the paper's video schedule)."""

    def factor(step: int) -> float:
        return 1.0 if warmup_steps <= 0 else min(1.0, (step + 1) / warmup_steps)

    return factor


def warmup_cosine(warmup_steps: int, total_steps: int | None) -> Callable[[int], float]:
    """Linear warm-up, then cosine decay to 0 at `total_steps` (constant when the total is unknown)."""
    warm = warmup_constant(warmup_steps)

    def factor(step: int) -> float:
        if step < warmup_steps or not total_steps or total_steps <= warmup_steps:
            return warm(step)
        progress = min(1.0, (step - warmup_steps) / (total_steps - warmup_steps))
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


SCHEDULES = ("constant", "cosine")


def warmup_then(decay: str, warmup_steps: int, total_steps: int | None) -> Callable[[int], float]:
    """The multiplier after a linear warm-up: `constant`, or `cosine` decay to 0 at `total_steps`."""
    if decay == "constant":
        return warmup_constant(warmup_steps)
    if decay == "cosine":
        return warmup_cosine(warmup_steps, total_steps)
    raise ValueError(f"unknown learning-rate decay {decay!r}; choose one of {', '.join(SCHEDULES)}")


def adamw_with_warmup(parameters, lr: float, warmup_steps: int, weight_decay: float,
                      betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                      decay: str = "constant", total_steps: int | None = None) -> dict:
    """Lightning's `configure_optimizers` answer for AdamW with a per-step linear warm-up, then a constant rate
    (or, with decay="cosine", a cosine decay to 0 at `total_steps`)."""
    import torch

    optimizer = torch.optim.AdamW(parameters, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_then(decay, warmup_steps, total_steps))
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
