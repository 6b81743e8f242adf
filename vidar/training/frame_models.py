"""What the small models trained from scratch on single frames share (the progress model, the frame autoencoder):
their LightningModule's optimizer, and loading one back from a weights file that records its shape."""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path

import lightning as L
from torch import Tensor, nn

from vidar.checkpoints import load_weights, stored_identity
from vidar.errors import ConfigError
from vidar.training.checks import require_finite_loss
from vidar.training.schedules import adamw_with_warmup


class FrameModelModule(L.LightningModule, ABC):
    """Trains `model` (which has an `identity`) with AdamW and a linear warm-up on the batches' `loss`, logged as
    `train_metric`; subclasses define `loss` and their validation."""

    what = "model"
    """The model's name in messages."""
    train_metric = "train_loss"

    def __init__(self, model: nn.Module, lr: float, warmup_steps: int, weight_decay: float) -> None:
        super().__init__()
        if not lr > 0:
            raise ConfigError(f"the {self.what}'s lr must be positive, got {lr}")
        self.model = model
        self.lr, self.warmup_steps, self.weight_decay = float(lr), int(warmup_steps), float(weight_decay)

    @abstractmethod
    def loss(self, batch: dict[str, Tensor]) -> Tensor:
        """The training loss of one batch."""

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss = self.loss(batch)
        require_finite_loss(loss, self.global_step, self.what)
        self.log(self.train_metric, loss, prog_bar=True)
        return loss

    def configure_optimizers(self):
        return adamw_with_warmup(self.model.parameters(), self.lr, self.warmup_steps, self.weight_decay)

    @classmethod
    def load(cls, path: str | Path, name: str, build: Callable[..., nn.Module], how_to_train: str) -> nn.Module:
        """The model a stage saved in `path` (its module's weights, with the identity `name` and the model's
        params), rebuilt with `build(**params)`, in eval mode. `how_to_train` ends the message of a missing file."""
        path = Path(str(path)).expanduser()
        if not path.is_file():
            raise ConfigError(f"no {cls.what} at {path}; {how_to_train}")
        stored = stored_identity(path)
        if stored.get("name") != name:
            raise ConfigError(f"{path} holds weights of {stored.get('name') or 'an unnamed model'}, not a {cls.what}; "
                              f"{how_to_train}")
        model = build(**json.loads(stored["params"]))
        load_weights(cls(model, lr=1.0, warmup_steps=0, weight_decay=0.0), path, model.identity)
        return model.eval()
