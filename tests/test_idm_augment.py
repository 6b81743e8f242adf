"""IDM augmentation: the mirror flip is its own inverse and swaps the arms, jitter keeps shape and range."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vidar.data.augment import AugmentedDataset, FrameAugment, mirror_permutation
from vidar.data.datamodule import FrameDataModule
from vidar.embodiment import get_embodiment
from vidar.data.observation import layout
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError

H, W = 48, 32


def _item(seed: int = 0) -> dict[str, torch.Tensor]:
    """A random frame in [-1,1] with a random action and qpos."""
    gen = torch.Generator().manual_seed(seed)
    return {"frame": torch.rand(3, H, W, generator=gen) * 2 - 1, "action": torch.randn(14, generator=gen),
            "qpos": torch.randn(14, generator=gen)}


def test_flip_is_its_own_inverse() -> None:
    augment = FrameAugment(flip=True)
    item = _item()
    once = augment.flip(item)
    assert not torch.equal(once["frame"], item["frame"]) and not torch.equal(once["action"], item["action"])
    twice = augment.flip(once)
    for key in ("frame", "action", "qpos"):
        torch.testing.assert_close(twice[key], item[key], rtol=0, atol=0)


def test_flip_swaps_the_arms_and_negates_waist_and_roll_joints() -> None:
    order, signs = mirror_permutation(get_embodiment("aloha"))
    assert order == [*range(7, 14), *range(7)]
    assert [i for i, s in enumerate(signs.tolist()) if s < 0] == [0, 3, 5, 7, 10, 12]
    action = torch.arange(14.0)
    flipped = FrameAugment(flip=True).flip({"frame": torch.zeros(3, H, W), "action": action})["action"]
    assert flipped.tolist() == [-7, 8, 9, -10, 11, -12, 13, -0.0, 1, 2, -3, 4, -5, 6]


def test_flipped_frame_is_each_view_mirrored_with_the_wrist_cells_swapped() -> None:
    frame = _item()["frame"]
    flipped = FrameAugment(flip=True).flip({"frame": frame, "action": torch.zeros(14)})["frame"]
    regions = layout(get_embodiment("aloha"), H, W)
    top, left, right = (regions[n] for n in ("top", "left_wrist", "right_wrist"))

    def view(image: torch.Tensor, region: tuple[int, int, int, int]) -> torch.Tensor:
        y0, y1, x0, x1 = region
        return image[:, y0:y1, x0:x1]

    torch.testing.assert_close(view(flipped, top), view(frame, top).flip(-1))
    torch.testing.assert_close(view(flipped, left), view(frame, right).flip(-1))
    torch.testing.assert_close(view(flipped, right), view(frame, left).flip(-1))


def test_color_jitter_keeps_shape_and_range_and_changes_pixels() -> None:
    torch.manual_seed(0)
    augment = FrameAugment(color_jitter=0.4)
    item = _item()
    out = augment(item)
    assert out["frame"].shape == item["frame"].shape and out["frame"].dtype == torch.float32
    assert out["frame"].min() >= -1 and out["frame"].max() <= 1
    assert not torch.equal(out["frame"], item["frame"])
    torch.testing.assert_close(out["action"], item["action"])


def test_bad_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="color_jitter"):
        FrameAugment(color_jitter=1.5)
    with pytest.raises(ConfigError, match="unknown keys"):
        FrameAugment.from_config({"hue": 0.1}, "aloha")
    assert FrameAugment.from_config({"color_jitter": 0.0, "flip": False}, "aloha") is None


def test_datamodule_augments_training_items_only(tmp_path: Path) -> None:
    ensure_synthetic_dataset(tmp_path, episodes=2, num_steps=6, seed=1, height=24, width=32)
    datamodule = FrameDataModule([{"root": str(tmp_path)}], H, W, batch_size=2,
                                 augment={"color_jitter": 0.2, "flip": 1.0})
    datamodule.setup("fit")
    (train,) = datamodule.train_sets
    assert isinstance(train, AugmentedDataset) and not isinstance(datamodule.val_set, AugmentedDataset)
    plain = train.dataset[0]
    torch.testing.assert_close(train[0]["action"], FrameAugment(flip=True).flip(plain)["action"])
    torch.testing.assert_close(datamodule.train_actions()[0], plain["action"])
