"""Per-dimension z-scoring of actions, with statistics fitted on training data and kept in checkpoints."""

from __future__ import annotations

import logging

import torch
from torch import Tensor, nn

from vidar.errors import ConfigError, DataError

log = logging.getLogger(__name__)


class ActionNormalizer(nn.Module):
    """Maps real-unit actions to z-scores and back; `mean`, `std` and `fitted` are state_dict buffers.

    A dimension whose spread is below `min_std` (a joint that never moves in the training data) is
    scaled by `min_std` instead, so its z-scores stay bounded on data where it does move.
    """

    mean: Tensor
    std: Tensor
    fitted: Tensor

    def __init__(self, action_dim: int, min_std: float = 1e-2) -> None:
        super().__init__()
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
            raise ConfigError(f"action_dim must be a positive integer, got {action_dim} (idm.params.action_dim: null "
                              "takes the target embodiment's when the IDM is built for one)")
        if not min_std > 0:
            raise ConfigError(f"min_std must be positive, got {min_std}; use a small value such as 1e-2")
        self.action_dim = action_dim
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(action_dim))
        self.register_buffer("std", torch.ones(action_dim))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def is_fitted(self) -> bool:
        """Whether `fit` has run (or fitted statistics were loaded from a checkpoint)."""
        return bool(self.fitted)

    @torch.no_grad()
    def fit(self, actions: Tensor) -> ActionNormalizer:
        """Set `mean` and `std` from training actions [N, action_dim] (population std, floored at `min_std`)."""
        if actions.ndim != 2 or actions.shape[1] != self.action_dim or actions.shape[0] < 1:
            raise DataError(
                f"the action normaliser needs actions of shape [N, {self.action_dim}] with N >= 1, "
                f"got {tuple(actions.shape)}; check the embodiment's action_dim and the training data"
            )
        data = actions.detach().to(device="cpu", dtype=torch.float64)
        if not torch.isfinite(data).all():
            bad = (~torch.isfinite(data)).any(dim=0).nonzero().flatten().tolist()
            raise DataError(f"training actions contain NaN or inf in dimensions {bad}; clean the episodes first")
        self.mean.copy_(data.mean(dim=0))
        self.std.copy_(data.std(dim=0, unbiased=False).clamp_min(self.min_std))
        self.fitted.fill_(True)
        log.info("fitted the action normaliser on %d actions", actions.shape[0])
        return self

    def normalize(self, actions: Tensor) -> Tensor:
        """Real-unit actions [..., action_dim] -> z-scores."""
        self._require_fitted()
        return (actions - self.mean) / self.std

    def denormalize(self, z: Tensor) -> Tensor:
        """Z-scores [..., action_dim] -> real-unit actions."""
        self._require_fitted()
        return z * self.std + self.mean

    def _require_fitted(self) -> None:
        """Raise ConfigError when the statistics were never fitted nor loaded."""
        if not self.is_fitted:
            raise ConfigError(
                "the action normaliser is not fitted: call `normalizer.fit(train_actions)`, train through "
                "IDMModule (it fits on the training data at the start of fit), or load a trained checkpoint"
            )

    def extra_repr(self) -> str:
        """Shown in the module's repr."""
        return f"action_dim={self.action_dim}, min_std={self.min_std}, fitted={self.is_fitted}"
