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


def warmup_cooldown(warmup_steps: int, spent: Callable[[], float], cooldown: float) -> Callable[[int], float]:
    """Linear warm-up, constant, then a linear decay to 0 over the last `cooldown` fraction of the budget
    (warm-up, stable, decay). `spent()` is the fraction of the budget used so far, so the decay lands on the end of
    a wall-clock budget whatever the step rate turns out to be."""
    if not 0.0 < cooldown <= 1.0:
        raise ValueError(f"the cool-down is a fraction of the budget in (0, 1], got {cooldown}")
    warm = warmup_constant(warmup_steps)

    def factor(step: int) -> float:
        return warm(step) * min(1.0, max(0.0, 1.0 - spent()) / cooldown)

    return factor


SCHEDULES = ("constant", "cosine", "cooldown")


def warmup_then(decay: str, warmup_steps: int, total_steps: int | None, spent: Callable[[], float] | None = None,
                cooldown: float = 0.2) -> Callable[[int], float]:
    """The multiplier after a linear warm-up: `constant`, `cosine` decay to 0 at `total_steps`, or `cooldown`:
    constant, then linear to 0 over the last `cooldown` of the budget as `spent()` measures it."""
    if decay == "constant":
        return warmup_constant(warmup_steps)
    if decay == "cosine":
        return warmup_cosine(warmup_steps, total_steps)
    if decay == "cooldown":
        if spent is None:
            raise ValueError("lr decay `cooldown` needs `spent`, the fraction of the budget used")
        return warmup_cooldown(warmup_steps, spent, cooldown)
    raise ValueError(f"unknown learning-rate decay {decay!r}; choose one of {', '.join(SCHEDULES)}")


def fit_timer(trainer):
    """The Lightning Timer that `max_time` adds to a trainer (restored from the checkpoint on resume), or None."""
    from lightning.pytorch.callbacks import Timer

    return next((c for c in trainer.callbacks if isinstance(c, Timer)), None)


def budget_spent(trainer) -> float:
    """The fraction of a Lightning fit's budget used: the larger of its steps over `max_steps` and its training
    time over `max_time` (`fit_timer`). Rank 0's figure on every rank, so that all ranks step at one rate."""
    spent = trainer.global_step / trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else 0.0
    timer = fit_timer(trainer)
    remaining = timer.time_remaining() if timer is not None else None
    if remaining is not None:
        elapsed = timer.time_elapsed()
        spent = max(spent, elapsed / max(elapsed + remaining, 1e-9))
    return min(1.0, float(trainer.strategy.broadcast(spent)))


def adamw_with_warmup(parameters, lr: float, warmup_steps: int, weight_decay: float,
                      betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8,
                      decay: str = "constant", total_steps: int | None = None,
                      spent: Callable[[], float] | None = None, cooldown: float = 0.2) -> dict:
    """Lightning's `configure_optimizers` answer for AdamW with a per-step linear warm-up, then a constant rate
    (or, with decay="cosine", a cosine decay to 0 at `total_steps`; with decay="cooldown", linear to 0 over the
    last `cooldown` of the budget that `spent()` measures)."""
    import torch

    optimizer = torch.optim.AdamW(parameters, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay)
    factor = warmup_then(decay, warmup_steps, total_steps, spent, cooldown)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
