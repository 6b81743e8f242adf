"""Action metrics of an IDM, including the paper's per-prediction success criterion."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from vidar.errors import ConfigError


def action_metrics(
    pred: Tensor,
    target: Tensor,
    gripper_indices: Sequence[int],
    joint_tol: float = 0.06,
    gripper_tol: float = 0.6,
    tolerances: Sequence[float] | None = None,
) -> dict[str, Tensor]:
    """Accuracy, mean L1 and per-dimension L1 (`l1/<index>`) of real-unit actions [B, A].

    A prediction counts as accurate when every joint is within `joint_tol` and every gripper
    within `gripper_tol` of the target (both arms), as in the paper; `tolerances` (one per entry, an
    embodiment's `tolerances`) replaces both. `accuracy/joints` and `accuracy/grippers` report each half
    of the criterion alone.
    """
    if pred.shape != target.shape or pred.ndim != 2:
        raise ConfigError(
            f"action_metrics needs pred and target of the same shape [B, A], got {tuple(pred.shape)} "
            f"and {tuple(target.shape)}"
        )
    dim = pred.shape[1]
    grippers = sorted({int(i) for i in gripper_indices})
    if any(not 0 <= i < dim for i in grippers):
        raise ConfigError(f"gripper_indices {grippers} fall outside the {dim} action dimensions")
    error = (pred.detach().float() - target.detach().float()).abs()
    is_gripper = torch.zeros(dim, dtype=torch.bool, device=error.device)
    is_gripper[grippers] = True
    if tolerances is None:
        tol = torch.where(is_gripper, torch.tensor(float(gripper_tol)), torch.tensor(float(joint_tol)))
    else:
        tol = torch.as_tensor(list(tolerances), dtype=error.dtype)
        if tol.shape != (dim,):
            raise ConfigError(f"action_metrics got {tol.numel()} tolerances for {dim} action dimensions")
    tol = tol.to(device=error.device, dtype=error.dtype)
    ok = error < tol
    joints_ok = ok[:, ~is_gripper].all(dim=1)
    grippers_ok = ok[:, is_gripper].all(dim=1)
    metrics = {
        "accuracy": (joints_ok & grippers_ok).float().mean(),
        "accuracy/joints": joints_ok.float().mean(),
        "accuracy/grippers": grippers_ok.float().mean(),
        "l1": error.mean(),
    }
    per_dim = error.mean(dim=0)
    metrics.update({f"l1/{i}": per_dim[i] for i in range(dim)})
    return metrics
