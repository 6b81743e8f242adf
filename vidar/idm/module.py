"""The LightningModule that trains any `InverseDynamics` model on (frame, action) pairs."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor

from vidar.errors import ConfigError
from vidar.idm.base import IDMOutput, InverseDynamics
from vidar.idm.masks import hard_mask, mask_panel, save_mask_panel
from vidar.idm.metrics import action_metrics
from vidar.training.checks import require_finite_loss
from vidar.training.distributed import clip_gradients
from vidar.training.schedules import warmup_cosine

log = logging.getLogger(__name__)


class IDMModule(L.LightningModule):
    """Trains `model` with AdamW and a linear warm-up then cosine decay (paper defaults).

    When the model's output carries a `mask` in aux (MIDM), each validation logs every split's
    `idm/<split>_mask_coverage` (the fraction of pixels the hard mask lets through to the regressor)
    and writes the first `mask_images` frames of each split as rows of input | mask | masked input to
    `<default_root_dir>/masks/step{N}_<split>.png`.

    Batches are dicts with `frame` [B,3,H,W] in [-1,1] and real-unit `action` [B, A]. When the
    model's normaliser is not fitted at the start of fit, it is fitted on all training actions
    (the datamodule's `train_actions()`, else one pass over its train dataloader). `train_frames`, when given,
    transforms each training batch's frames (not the validation's) before the model sees them, e.g.
    `vidar.idm.codec_round_trip.CodecRoundTrip`.
    """

    def __init__(
        self,
        model: InverseDynamics,
        lr: float = 5e-4,
        warmup_steps: int = 6000,
        weight_decay: float = 1e-2,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        total_steps: int | None = None,
        gripper_indices: Sequence[int] = (6, 13),
        mask_images: int = 4,
        tolerances: Sequence[float] | None = None,
        train_frames: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        super().__init__()
        if not lr > 0:
            raise ConfigError(f"idm lr must be positive, got {lr}")
        if warmup_steps < 0:
            raise ConfigError(f"idm warmup_steps must be >= 0, got {warmup_steps}")
        if total_steps is not None and total_steps < 1:
            raise ConfigError(f"idm total_steps must be a positive integer or null, got {total_steps}")
        self.model = model
        self.gripper_indices = tuple(int(i) for i in gripper_indices)
        self.tolerances = None if tolerances is None else tuple(float(t) for t in tolerances)
        self.mask_images = int(mask_images)
        self.train_frames = train_frames
        self._mask_rows: dict[str, Tensor] = {}
        self.save_hyperparameters(ignore=["model", "train_frames"])

    def forward(self, frames: Tensor) -> IDMOutput:
        """The model's output (normalised actions and auxiliary tensors) for frames [B,3,H,W]."""
        return self.model.checked(frames)

    def on_fit_start(self) -> None:
        """Fit the action normaliser on the training actions unless it is fitted or was loaded."""
        if self.model.normalizer.is_fitted:
            return
        self.model.normalizer.fit(self._training_actions())

    def _training_actions(self) -> Tensor:
        """All actions of the training set [N, A], through the datamodule's fast path when it has one."""
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None:
            raise ConfigError(
                "the IDM's action normaliser is not fitted and the training data came without a datamodule; "
                "pass a datamodule with `train_actions()` (e.g. FrameDataModule) or call "
                "`model.normalizer.fit(actions)` before training"
            )
        fast = getattr(datamodule, "train_actions", None)
        if callable(fast):
            return torch.as_tensor(fast(), dtype=torch.float32)
        log.info("datamodule has no train_actions(); reading every training batch to fit the normaliser")
        return torch.cat([batch["action"].float() for batch in datamodule.train_dataloader()])

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """Loss of one batch; a NaN or infinite loss stops training with a TrainingError."""
        frames, actions = batch["frame"], batch["action"]
        if self.train_frames is not None:
            frames = self.train_frames(frames)
        loss, terms = self.model.loss(self.model.checked(frames), actions)
        require_finite_loss(loss, self.global_step, "IDM")
        size = frames.shape[0]
        self.log("idm/train_loss", loss, prog_bar=True, batch_size=size)
        for name, value in terms.items():
            self.log(f"idm/train_{name}", value, batch_size=size)
        return loss

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> None:
        """Loss, accuracy (paper criterion), L1 and per-dimension L1 on real-unit actions, per split.

        The target's held-out episodes log `idm/val_*`; named evaluation splits (the datamodule's
        `val_names`, e.g. `unseen_background`) log `idm/<name>_*`.
        """
        frames, actions = batch["frame"], batch["action"]
        output = self.model.checked(frames)
        loss, _ = self.model.loss(output, actions)
        pred = self.model.normalizer.denormalize(output.actions)
        metrics = action_metrics(pred, actions.to(pred.dtype), self.gripper_indices, tolerances=self.tolerances)
        split = self._split_name(dataloader_idx)
        size, prefix = frames.shape[0], f"idm/{split}_"
        self.log(prefix + "accuracy", metrics.pop("accuracy"), prog_bar=dataloader_idx == 0, batch_size=size,
                 add_dataloader_idx=False)
        values = {"loss": loss, "l1": metrics.pop("l1"), **metrics}
        if "mask" in output.aux:
            values["mask_coverage"] = hard_mask(output.aux).mean()
        self.log_dict({prefix + k: v for k, v in values.items()}, batch_size=size, add_dataloader_idx=False)
        if batch_idx == 0 and "mask" in output.aux and self.mask_images > 0:
            self._mask_rows[split] = mask_panel(frames[: self.mask_images], output.aux)

    def _split_name(self, dataloader_idx: int) -> str:
        """The datamodule's name for a validation dataloader (`val_names`); `val` without names."""
        datamodule = getattr(self._trainer, "datamodule", None) if self._trainer is not None else None
        names = getattr(datamodule, "val_names", None) or ["val"]
        return names[dataloader_idx]

    def on_validation_epoch_end(self) -> None:
        """Write this validation's mask picture of each split (rank 0 only)."""
        panels, self._mask_rows = self._mask_rows, {}
        if not panels or not self.trainer.is_global_zero:
            return
        folder = Path(self.trainer.default_root_dir) / "masks"
        for split, rows in panels.items():
            log.debug("wrote %s", save_mask_panel(rows, folder / f"step{self.global_step}_{split}.png"))

    def predict_step(self, batch: dict[str, Tensor] | Tensor, batch_idx: int) -> Tensor:
        """Real-unit actions [B, A] for a batch dict (its `frame`) or a frame tensor."""
        frames = batch["frame"] if isinstance(batch, dict) else batch
        return self.model.normalizer.denormalize(self.model.checked(frames).actions)

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        clip_gradients(self, optimizer, gradient_clip_val, gradient_clip_algorithm)

    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW with per-step linear warm-up, then cosine decay to 0 at the known total step count."""
        hp = self.hparams
        optimizer = torch.optim.AdamW(
            [p for p in self.model.parameters() if p.requires_grad],
            lr=hp.lr,
            betas=tuple(hp.betas),
            eps=hp.eps,
            weight_decay=hp.weight_decay,
        )
        total = hp.total_steps
        if total is None and self.trainer.max_steps > 0:
            total = self.trainer.max_steps
        if total is not None and total <= hp.warmup_steps:
            log.warning(
                "idm total_steps=%d <= warmup_steps=%d: training ends inside the warm-up, so the learning rate "
                "stays below lr=%g and never decays; lower idm warmup_steps",
                total, hp.warmup_steps, hp.lr,
            )
        schedule = warmup_cosine(hp.warmup_steps, total)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
