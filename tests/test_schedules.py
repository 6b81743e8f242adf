"""The learning-rate schedules: the cool-down follows a stage's budget, in steps or in minutes."""

from datetime import timedelta
from types import SimpleNamespace

import pytest
from lightning.pytorch.callbacks import Timer

from vidar.training.schedules import budget_spent, warmup_then


def trainer_at(step: int, max_steps: int, minutes: float | None = None, budget_minutes: float | None = None):
    """A stand-in for a Lightning trainer `minutes` into a fit (a Timer restored as a resumed run restores it)."""
    callbacks = []
    if budget_minutes is not None:
        timer = Timer(duration=timedelta(minutes=budget_minutes))
        timer.load_state_dict({"time_elapsed": {"train": 60.0 * (minutes or 0.0)}})
        callbacks.append(timer)
    return SimpleNamespace(global_step=step, max_steps=max_steps, callbacks=callbacks,
                           strategy=SimpleNamespace(broadcast=lambda value: value))


def test_the_budget_spent_is_the_larger_of_the_steps_and_the_minutes():
    assert budget_spent(trainer_at(250, 1000)) == pytest.approx(0.25)
    assert budget_spent(trainer_at(250, 30000, minutes=45, budget_minutes=90)) == pytest.approx(0.5)
    assert budget_spent(trainer_at(900, 1000, minutes=45, budget_minutes=90)) == pytest.approx(0.9)
    assert budget_spent(trainer_at(10, 1000, minutes=95, budget_minutes=90)) == 1.0


def test_the_cooldown_holds_the_rate_then_falls_linearly_to_zero_at_the_end_of_the_minutes():
    clock = {"minutes": 0.0}
    spent = lambda: budget_spent(trainer_at(100, 30000, clock["minutes"], budget_minutes=90))  # noqa: E731
    factor = warmup_then("cooldown", 10, None, spent, cooldown=0.2)
    assert factor(4) == pytest.approx(0.5)  # the warm-up, by steps
    rates = {}
    for minutes in (30, 72, 81, 90):
        clock["minutes"] = minutes
        rates[minutes] = factor(5000)
    assert rates == {30: pytest.approx(1.0), 72: pytest.approx(1.0), 81: pytest.approx(0.5), 90: pytest.approx(0.0)}


def test_a_cooldown_outside_the_budget_or_without_a_measure_is_refused():
    with pytest.raises(ValueError, match=r"fraction of the budget in \(0, 1\], got 0.0"):
        warmup_then("cooldown", 0, None, lambda: 0.0, cooldown=0.0)
    with pytest.raises(ValueError, match="needs `spent`"):
        warmup_then("cooldown", 0, None)
