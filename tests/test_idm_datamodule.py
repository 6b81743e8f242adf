"""FrameDataModule for the IDM: held-out episodes and the fast path to all training actions."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from vidar.data.datamodule import FrameDataModule
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import DataError


def test_holds_out_last_episodes_and_train_actions_match_items(tmp_path: Path) -> None:
    files = ensure_synthetic_dataset(tmp_path, episodes=3, num_steps=12, seed=1, height=24, width=32)
    datamodule = FrameDataModule([{"root": str(tmp_path)}], 48, 32, batch_size=4, val_episodes=1, stride=2)
    datamodule.setup("fit")
    (train,) = datamodule.train_sets
    assert len(train) == 12 and len(datamodule.val_set) == 6
    expected = torch.stack([train[i]["action"] for i in range(len(train))])
    torch.testing.assert_close(datamodule.train_actions(), expected)
    val = torch.stack([datamodule.val_set[i]["action"] for i in range(len(datamodule.val_set))])
    assert not any(torch.equal(val[0], row) for row in expected)
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["frame"].shape == (4, 3, 48, 32) and batch["action"].shape == (4, 14)
    assert len(files) == 3


def test_single_episode_serves_both_and_warns(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    ensure_synthetic_dataset(tmp_path, episodes=1, num_steps=6, seed=2, height=24, width=32)
    datamodule = FrameDataModule([{"root": str(tmp_path)}], 48, 32, batch_size=2)
    with caplog.at_level(logging.WARNING):
        datamodule.setup("fit")
    assert "one episode" in caplog.text
    assert len(datamodule.train_sets[0]) == len(datamodule.val_set) == 6
    assert datamodule.train_actions().shape == (6, 14)


def test_a_missing_folder_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="does not exist"):
        FrameDataModule([{"root": str(tmp_path / "nowhere")}], 48, 32, batch_size=2).setup("fit")


def test_evaluation_splits_are_validated_by_name_without_augmentation(tmp_path: Path) -> None:
    ensure_synthetic_dataset(tmp_path / "target", episodes=2, num_steps=8, seed=1, height=24, width=32)
    ensure_synthetic_dataset(tmp_path / "other", episodes=1, num_steps=6, seed=9, height=24, width=32, style=1)
    datamodule = FrameDataModule(
        [{"root": str(tmp_path / "target")}], 48, 32, batch_size=4, augment={"color_jitter": 0.5},
        eval_sources={"other": {"root": str(tmp_path / "other")}},
    )
    assert datamodule.val_names == ["val", "other"]
    loaders = datamodule.val_dataloader()
    assert [len(loader.dataset) for loader in loaders] == [8, 6]
    splits = datamodule.split_datasets()
    assert list(splits) == ["train", "val", "other"]
    # the summary sees the training frames as stored, not jittered
    first = splits["train"][0]["frame"]
    assert torch.equal(first, splits["train"][0]["frame"]) and len(splits["train"]) == 8
    with pytest.raises(DataError, match="reserved"):
        FrameDataModule([{"root": str(tmp_path / "target")}], 48, 32, 4, eval_sources={"val": {"root": "x"}})
    with pytest.raises(DataError, match="no `root`"):
        FrameDataModule([{"root": str(tmp_path / "target")}], 48, 32, 4, eval_sources={"bg": {}})


def test_training_episodes_can_be_validated_unaugmented_as_split_train(tmp_path: Path) -> None:
    ensure_synthetic_dataset(tmp_path / "target", episodes=4, num_steps=8, seed=1, height=24, width=32)
    ensure_synthetic_dataset(tmp_path / "extra", episodes=2, num_steps=6, seed=5, height=24, width=32, style=1)
    datamodule = FrameDataModule(
        [{"root": str(tmp_path / "target")}, {"root": str(tmp_path / "extra")}], 48, 32, batch_size=4,
        augment={"color_jitter": 0.5}, val_train_episodes=2,
        eval_sources={"other": {"root": str(tmp_path / "extra")}},
    )
    assert datamodule.val_names == ["val", "train", "other"]
    check = datamodule.val_dataloader()[1].dataset
    assert len(check) == 16  # the first 2 training episodes of the target, 8 frames each
    assert [e.label for e in check.store.episodes] == [e.label for e in datamodule.train_sets[0].dataset.store.episodes[:2]]
    assert torch.equal(check[3]["frame"], check[3]["frame"])  # not jittered
    assert [len(d) for d in datamodule.train_sets] == [24, 12]  # the extra source is trained on too
