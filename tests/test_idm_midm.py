"""MaskedIDM: straight-through gradient, the mask penalty, any input size, overfitting, checkpoints, pictures."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import overfit_idm, random_frames_and_actions
from lightning.pytorch.callbacks import ModelCheckpoint
from PIL import Image

from vidar import builders
from vidar.commands.train import train
from vidar.data.datamodule import FrameDataModule
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.idm.base import IDMOutput
from vidar.idm.midm import MaskedIDM, MaskUNet, straight_through_round
from vidar.idm.module import IDMModule

H, W = 48, 32


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread: on 2 shared cores, two threads fighting another process cost 30x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _batch(n: int = 8, seed: int = 0, size: tuple[int, int] = (H, W)) -> tuple[torch.Tensor, torch.Tensor]:
    return random_frames_and_actions(n, seed, size)


def _train(model: MaskedIDM, frames: torch.Tensor, actions: torch.Tensor, steps: int, lr: float = 2e-3) -> None:
    """A few Adam steps on one fixed batch."""
    model.normalizer.fit(actions)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    for _ in range(steps):
        loss, _ = model.loss(model(frames), actions)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def test_straight_through_gradient_reaches_the_mask_network() -> None:
    torch.manual_seed(0)
    model = MaskedIDM(width=8, mask_weight=0.0)
    frames, actions = _batch(n=2)
    model.normalizer.fit(actions)
    out = model(frames)
    assert isinstance(out, IDMOutput) and out.actions.shape == (2, 14)
    hard, soft = out.aux["hard_mask"], out.aux["mask"]
    assert soft.shape == hard.shape == (2, 1, H, W)
    assert 0 <= soft.min() and soft.max() <= 1 and set(hard.unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(hard, soft.round())
    loss, terms = model.loss(out, actions)
    assert set(terms) == {"huber", "mask", "hard_mask"}
    loss.backward()
    for name, param in model.mask_net.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, f"no gradient reaches mask_net.{name}"


def test_straight_through_round_forwards_hard_and_backwards_identity() -> None:
    soft = torch.tensor([0.2, 0.7, 0.9], requires_grad=True)
    hard = straight_through_round(soft)
    assert hard.tolist() == [0.0, 1.0, 1.0]
    (hard * torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert soft.grad.tolist() == [1.0, 2.0, 3.0]


def test_mask_term_pushes_the_mask_mean_down_as_lambda_grows() -> None:
    frames, actions = _batch(n=4, seed=1)
    means = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        model = MaskedIDM(width=8, mask_weight=weight)
        _train(model, frames, actions, steps=20)
        with torch.no_grad():
            means[weight] = model(frames).aux["mask"].mean().item()
    assert means[1.0] < means[0.0] - 0.1, means


def test_mask_works_at_odd_sizes_one_after_another() -> None:
    torch.manual_seed(0)
    model = MaskedIDM(width=8)
    model.normalizer.fit(torch.rand(4, 14))
    for size in ((50, 38), (37, 29), (72, 64)):
        out = model(torch.rand(2, 3, *size) * 2 - 1)
        assert out.aux["mask"].shape == (2, 1, *size) and out.actions.shape == (2, 14)
    assert MaskUNet(width=4, levels=3)(torch.zeros(1, 3, 9, 13)).shape == (1, 1, 9, 13)


def test_strided_mask_is_full_size_follows_the_pooled_frame_and_still_learns() -> None:
    torch.manual_seed(0)
    model = MaskedIDM(width=8, mask_stride=2)
    frames, actions = _batch(n=2, size=(37, 29))
    model.normalizer.fit(actions)
    out = model(frames)
    assert out.aux["mask"].shape == (2, 1, 37, 29)
    # the logits are those of the U-Net on the 2x-pooled frame, upsampled
    pooled = model.mask_net(torch.nn.functional.avg_pool2d(frames, 2, ceil_mode=True))
    assert pooled.shape[-2:] == (19, 15)
    assert torch.allclose(model.mask_logits(frames)[..., ::2, ::2].mean(), pooled.mean(), atol=0.05)
    loss, _ = model.loss(out, actions)
    loss.backward()
    assert model.mask_net.stem[0].weight.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match="mask_stride"):
        MaskedIDM(width=8, mask_stride=0)


def test_overfits_eight_frames_to_full_accuracy() -> None:
    torch.manual_seed(0)
    frames, actions = _batch()
    accuracy, step, _ = overfit_idm(MaskedIDM(width=8), frames, actions, lr=1e-3)
    assert accuracy == 1.0, f"accuracy {accuracy} after {step} steps"


def test_bad_params_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="depth=19"):
        MaskedIDM(depth=19)
    with pytest.raises(ConfigError, match="mask_weight"):
        MaskedIDM(mask_weight=-1.0)
    with pytest.raises(ConfigError, match="levels"):
        MaskedIDM(levels=0)


def test_checkpoint_reloads_and_validation_writes_mask_pictures(tmp_path: Path) -> None:
    root = tmp_path / "data"
    ensure_synthetic_dataset(root, episodes=2, num_steps=16, seed=5, height=32, width=32)
    L.seed_everything(0)
    datamodule = FrameDataModule([{"root": str(root)}], H, W, batch_size=8, stride=2,
                                 augment={"color_jitter": 0.2, "flip": True})
    module = IDMModule(MaskedIDM(width=8), lr=1e-3, warmup_steps=1, mask_images=2)
    checkpoint = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = L.Trainer(
        max_steps=2, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=str(tmp_path / "run"), callbacks=[checkpoint],
        val_check_interval=2, check_val_every_n_epoch=None, limit_val_batches=1, num_sanity_val_steps=0,
    )
    trainer.fit(module, datamodule=datamodule)
    picture = tmp_path / "run" / "masks" / "step2_val.png"
    assert picture.is_file()
    with Image.open(picture) as image:
        assert image.size == (3 * W + 4, 2 * H + 3)
    assert "idm/train_mask" in trainer.callback_metrics
    # the logged coverage is the fraction of pixels the hard mask passed on the validated batch
    val_frames = next(iter(datamodule.val_dataloader()))["frame"]
    module.model.eval()
    with torch.no_grad():
        passed = module.model(val_frames).aux["hard_mask"].mean()
    torch.testing.assert_close(trainer.callback_metrics["idm/val_mask_coverage"], passed)
    assert 0.0 < float(passed) < 1.0

    frames = val_frames[:3]
    expected = module.model.predict(frames)
    reloaded = IDMModule.load_from_checkpoint(checkpoint.last_model_path, model=MaskedIDM(width=8), weights_only=True)
    torch.testing.assert_close(reloaded.model.predict(frames), expected)


def test_midm_config_takes_idm_mask_weight(compose_config) -> None:
    cfg = compose_config("idm=midm", "idm.mask_weight=0.1")
    assert cfg.idm.params.mask_weight == 0.1
    model = builders.build_idm(compose_config("idm=midm", "idm.params.width=4").idm, "aloha")
    assert isinstance(model, MaskedIDM) and model.mask_weight == pytest.approx(3e-3)


def test_train_idm_scores_every_named_split_in_metrics_json(compose_config, cache_dir, tmp_path: Path) -> None:
    heldout = cache_dir / "synthetic" / "heldout_style1"
    cfg = compose_config(
        "target=idm", "idm=midm", "idm.params.width=4", "idm.train.augment.flip=true",
        f"+data.idm_eval.other_style={{root: {heldout}, generate: {{kind: synthetic, episodes: 1, num_steps: 12, "
        "seed: 900, style: 1, instruction: wave}}",
    )
    train(cfg, tmp_path)
    metrics = json.loads((tmp_path / "idm" / "metrics.json").read_text())
    assert metrics["split"] == "val" and metrics["idm"] == "midm" and metrics["params"]["mask_weight"] == 3e-3
    assert list(metrics["splits"]) == ["train", "val", "other_style"]
    assert metrics["splits"]["other_style"]["items"] == 12 // cfg.idm.train.stride
    assert metrics["accuracy"] == metrics["splits"]["val"]["accuracy"]
    for split in metrics["splits"].values():
        assert 0 <= split["accuracy"] <= 1 and split["l1"] > 0 and len(split["l1_per_joint"]) == 14
        assert 0 < split["mask_coverage"] <= 1  # starts open (open_bias 1): most pixels pass
    assert "right_gripper" in metrics["l1_per_joint"]
    # the mask of every split: validation pictures along the way and one at the end, 4 frames each
    masks = tmp_path / "idm" / "masks"
    assert sorted(p.name for p in masks.glob("step*")) == ["step2_other_style.png", "step2_val.png"]
    for split in ("train", "val", "other_style"):
        with Image.open(masks / f"final_{split}.png") as image:
            rows = min(4, metrics["splits"][split]["items"])  # frames spread over the split, distinct
            assert image.size == (3 * cfg.data.width + 4, rows * (cfg.data.height + 1) + 1)
    # each split is also validated through the logger
    logged = (next((tmp_path / "idm").rglob("metrics.csv"))).read_text().splitlines()[0]
    assert "idm/val_accuracy" in logged and "idm/other_style_accuracy" in logged and "idm/other_style_l1" in logged
    assert "idm/other_style_mask_coverage" in logged
