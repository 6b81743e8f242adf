"""IDMModule: Lightning training on synthetic episodes, checkpoint round trip, optimiser schedule, errors."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from torch.utils.data import DataLoader

from vidar.data.datamodule import FrameDataModule
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError, TrainingError
from vidar.idm.module import IDMModule
from vidar.idm.resnet import ResNetIDM

H, W = 48, 32


class LossRecorder(Callback):
    """Keeps the training loss of every step."""

    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: dict, batch: dict, batch_idx: int
    ) -> None:
        """Record this step's loss."""
        self.losses.append(float(outputs["loss"]))


def _trainer(tmp_path: Path, max_steps: int, callbacks: list[Callback], **kwargs: object) -> L.Trainer:
    """A quiet CPU Trainer for `max_steps` steps."""
    options = dict(
        max_steps=max_steps, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=str(tmp_path), callbacks=callbacks,
    )
    options.update(kwargs)
    return L.Trainer(**options)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three tiny synthetic episodes of 40 steps, shared by this file's tests."""
    folder = tmp_path_factory.mktemp("idm_data")
    ensure_synthetic_dataset(folder, episodes=3, num_steps=40, seed=3, height=32, width=32)
    return folder


def test_fit_reduces_loss_and_checkpoint_restores_predictions(root: Path, tmp_path: Path) -> None:
    L.seed_everything(0)
    datamodule = FrameDataModule([{"root": str(root)}], H, W, batch_size=16)
    module = IDMModule(ResNetIDM(depth=18), lr=2e-3, warmup_steps=5)
    recorder = LossRecorder()
    checkpoint = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = _trainer(
        tmp_path, 40, [recorder, checkpoint], check_val_every_n_epoch=4, limit_val_batches=1, num_sanity_val_steps=1,
    )
    trainer.fit(module, datamodule=datamodule)

    losses = recorder.losses
    assert len(losses) == 40 and all(math.isfinite(x) for x in losses)
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.5 * first, f"loss went from {first:.4f} to {last:.4f}"
    assert {"idm/train_loss", "idm/val_accuracy", "idm/val_l1", "idm/val_l1/6"} <= set(trainer.callback_metrics)
    assert trainer.optimizers[0].param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-9)

    actions = datamodule.train_actions()
    norm = module.model.normalizer
    torch.testing.assert_close(norm.mean, actions.mean(0))
    torch.testing.assert_close(norm.std, actions.std(0, unbiased=False).clamp_min(norm.min_std))

    path = Path(checkpoint.last_model_path)
    assert path.is_file()
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert state["hyper_parameters"]["lr"] == 2e-3 and "model" not in state["hyper_parameters"]
    fresh = IDMModule(ResNetIDM(depth=18))
    assert not fresh.model.normalizer.is_fitted
    fresh.load_state_dict(state["state_dict"])
    assert fresh.model.normalizer.is_fitted
    torch.testing.assert_close(fresh.model.normalizer.mean, norm.mean)
    torch.testing.assert_close(fresh.model.normalizer.std, norm.std)
    frames = next(iter(datamodule.val_dataloader()))["frame"][:4]
    expected = module.model.predict(frames)
    torch.testing.assert_close(fresh.model.predict(frames), expected)
    reloaded = IDMModule.load_from_checkpoint(path, model=ResNetIDM(depth=18), weights_only=True)
    assert reloaded.hparams.warmup_steps == 5
    torch.testing.assert_close(reloaded.model.predict(frames), expected)


def test_datamodule_without_train_actions_fits_from_its_loader(root: Path, tmp_path: Path) -> None:
    datamodule = FrameDataModule([{"root": str(root)}], H, W, batch_size=32)
    module = IDMModule(ResNetIDM(depth=18), warmup_steps=0)
    _trainer(tmp_path, 1, [], limit_val_batches=0, enable_checkpointing=False).fit(module, datamodule=datamodule)
    actions = FrameDataModule([{"root": str(root)}], H, W, batch_size=8).train_actions()
    torch.testing.assert_close(module.model.normalizer.mean, actions.mean(0))


def test_fit_without_datamodule_needs_a_fitted_normalizer(root: Path, tmp_path: Path) -> None:
    datamodule = FrameDataModule([{"root": str(root)}], H, W, batch_size=8)
    datamodule.setup("fit")
    module = IDMModule(ResNetIDM(depth=18))
    trainer = _trainer(tmp_path, 1, [], limit_val_batches=0, enable_checkpointing=False)
    with pytest.raises(ConfigError, match="train_actions"):
        trainer.fit(module, train_dataloaders=datamodule.train_dataloader())


def test_non_finite_loss_raises_training_error() -> None:
    module = IDMModule(ResNetIDM(depth=18), lr=1e-3)
    module.model.normalizer.fit(torch.rand(8, 14))
    batch = {"frame": torch.full((2, 3, H, W), float("nan")), "action": torch.rand(2, 14)}
    with pytest.raises(TrainingError, match=r"IDM loss is nan at step 0.*Lower the learning rate"):
        module.training_step(batch, 0)


def test_optimizer_uses_paper_defaults_and_warmup_cosine_to_total_steps() -> None:
    module = IDMModule(ResNetIDM(depth=18), total_steps=6100)
    config = module.configure_optimizers()
    optimizer, scheduler = config["optimizer"], config["lr_scheduler"]["scheduler"]
    group = optimizer.param_groups[0]
    assert isinstance(optimizer, torch.optim.AdamW)
    assert group["betas"] == (0.9, 0.999) and group["eps"] == 1e-8 and group["weight_decay"] == 1e-2
    assert config["lr_scheduler"]["interval"] == "step"
    assert group["lr"] == pytest.approx(5e-4 / 6000)
    for _ in range(6050):
        optimizer.step()
        scheduler.step()
    assert group["lr"] == pytest.approx(5e-4 * 0.5, rel=1e-3)
    for _ in range(50):
        optimizer.step()
        scheduler.step()
    assert group["lr"] == pytest.approx(0.0, abs=1e-12)


def test_bad_hyperparameters_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="lr"):
        IDMModule(ResNetIDM(depth=18), lr=0.0)
    with pytest.raises(ConfigError, match="total_steps"):
        IDMModule(ResNetIDM(depth=18), total_steps=0)


def test_predict_step_gives_real_unit_actions() -> None:
    module = IDMModule(ResNetIDM(depth=18))
    module.model.normalizer.fit(torch.rand(8, 14) * 10)
    module.eval()
    frames = torch.rand(2, 3, H, W) * 2 - 1
    with torch.no_grad():
        from_dict = module.predict_step({"frame": frames}, 0)
    torch.testing.assert_close(from_dict, module.model.predict(frames))
    loader = DataLoader([frames[0], frames[1]], batch_size=2)
    assert module.predict_step(next(iter(loader)), 0).shape == (2, 14)


def test_an_idm_breaking_its_output_contract_is_named_in_training_and_at_inference() -> None:
    from vidar import registry
    from vidar.errors import PluginError
    from vidar.idm.base import IDMOutput

    class Short(ResNetIDM):  # one action too few
        def forward(self, frames):
            return IDMOutput(super().forward(frames).actions[:, :-1])

    class Exploding(ResNetIDM):
        def forward(self, frames):
            return IDMOutput(super().forward(frames).actions * float("inf"))

    short = Short(depth=18)
    short.plugin_entry = registry.get_entry("idm", "resnet")
    module = IDMModule(short, lr=1e-3)
    module.model.normalizer.fit(torch.rand(8, 14))
    batch = {"frame": torch.rand(2, 3, H, W) * 2 - 1, "action": torch.rand(2, 14)}
    with pytest.raises(PluginError, match=r"idm 'resnet' from distribution 'vidar'.*shape \(2, 13\).*\[2, 14\]"):
        module.training_step(batch, 0)  # not a loss broadcast over the wrong shape
    with pytest.raises(PluginError, match="shape"):
        short.predict(batch["frame"])
    exploding = Exploding(depth=18)
    exploding.normalizer.fit(torch.rand(8, 14))
    with pytest.raises(PluginError, match="idm Exploding: forward\\(\\) returned NaN or infinite actions"):
        exploding.predict(batch["frame"])
