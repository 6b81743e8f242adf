"""Training-time augmentation of IDM items: colour jitter and the mirror flip that swaps the two arms.

The mirror flip reflects the scene in the plane between the two arms. For the aggregated frame
(top view above, [left wrist | right wrist] below) that is one horizontal flip of the whole frame:

* the top view is mirrored, so the arm on the image's left is the mirror image of the old right
  arm; it becomes the new left arm;
* the bottom strip [L | R] becomes [mirror(R) | mirror(L)]: the mirrored right wrist view now sits
  in the left-wrist cell, under the new left arm, so each camera already stays with its arm and
  no extra swap is needed (a per-view mirror would need the two cells swapped; `mirror_views`
  equals that and the tests check it).

The action (and qpos) halves of the two arms swap, and the joints whose angle changes sign under
a mirror in an arm's own vertical plane are negated: those turning about a vertical axis or about
the arm's length (for the ViperX: waist, forearm_roll, wrist_rotate; indices 0, 3, 5 of each arm).
Pitch joints (shoulder, elbow, wrist_angle) and the gripper keep their sign. This assumes the
joint zero pose is symmetric and the top camera sits in the mirror plane, as on ALOHA.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset
from torchvision.transforms import v2

from vidar.embodiment import EmbodimentSpec, get_embodiment
from vidar.errors import ConfigError

MIRRORED_JOINTS = ("waist", "forearm_roll", "wrist_rotate")
SIDES = ("left_", "right_")
_KEYS = {"color_jitter", "flip"}


def mirror_permutation(spec: EmbodimentSpec) -> tuple[list[int], Tensor]:
    """Index permutation swapping `left_*` and `right_*` actions, and the sign of each output entry."""
    names = list(spec.action_names)
    order, signs = [], []
    for name in names:
        side = next((s for s in SIDES if name.startswith(s)), None)
        if side is None:
            raise ConfigError(
                f"embodiment {spec.name!r} action {name!r} has no left_/right_ prefix, so the arms cannot be "
                "swapped; set idm.train.augment.flip=false"
            )
        other = SIDES[1 - SIDES.index(side)] + name[len(side):]
        if other not in names:
            raise ConfigError(f"embodiment {spec.name!r} has {name!r} but no {other!r}; set idm.train.augment.flip=false")
        order.append(names.index(other))
        signs.append(-1.0 if name[len(side):] in MIRRORED_JOINTS else 1.0)
    return order, torch.tensor(signs)


def mirror_actions(actions: Tensor, order: list[int], signs: Tensor) -> Tensor:
    """Mirror actions [..., A]: swap the arms' halves and negate the sign-changing joints."""
    return actions[..., order] * signs.to(actions)


def mirror_views(frame: Tensor, spec: EmbodimentSpec) -> Tensor:
    """The mirrored aggregated frame [..., 3, H, W]: one horizontal flip (see the module docstring)."""
    if len(spec.cameras) not in (1, 3):
        raise ConfigError(
            f"the mirror flip knows the 1-view and the top + two wrist views layouts, not {len(spec.cameras)} "
            f"views of {spec.name!r}; set idm.train.augment.flip=false"
        )
    return frame.flip(-1)


class FrameAugment:
    """Random colour jitter (brightness, contrast, saturation of strength `color_jitter`) and mirror flip.

    `flip` is False, True (probability 0.5) or a probability. Items are dicts with `frame` [3,H,W]
    in [-1,1], `action` [A] and optionally `qpos` [A]; randomness comes from torch's generator.
    """

    def __init__(self, color_jitter: float = 0.0, flip: bool | float = False, embodiment: str = "aloha") -> None:
        if not 0 <= float(color_jitter) < 1:
            raise ConfigError(f"idm.train.augment.color_jitter={color_jitter} must be in [0, 1); e.g. 0.2")
        probability = 0.5 if flip is True else float(flip)
        if not 0 <= probability <= 1:
            raise ConfigError(f"idm.train.augment.flip={flip} must be true, false or a probability in [0, 1]")
        self.spec = get_embodiment(embodiment)
        self.flip_probability = probability
        self.jitter = None
        if color_jitter > 0:
            s = float(color_jitter)
            self.jitter = v2.ColorJitter(brightness=s, contrast=s, saturation=s)
        self.order, self.signs = mirror_permutation(self.spec) if probability > 0 else ([], torch.ones(0))

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | None, embodiment: str) -> FrameAugment | None:
        """An augmenter from `idm.train.augment` ({color_jitter, flip}); None when it does nothing."""
        if not config:
            return None
        unknown = set(config) - _KEYS
        if unknown:
            raise ConfigError(f"idm.train.augment has unknown keys {sorted(unknown)}; allowed: {sorted(_KEYS)}")
        augment = cls(float(config.get("color_jitter", 0.0)), config.get("flip", False), embodiment)
        return augment if augment.jitter is not None or augment.flip_probability > 0 else None

    def flip(self, item: dict[str, Any]) -> dict[str, Any]:
        """The mirrored item (frame, action and qpos); applying it twice gives the item back."""
        if not self.order:
            self.order, self.signs = mirror_permutation(self.spec)
        out = dict(item)
        out["frame"] = mirror_views(item["frame"], self.spec)
        for key in ("action", "qpos"):
            if key in item:
                out[key] = mirror_actions(item[key], self.order, self.signs)
        return out

    def __call__(self, item: dict[str, Any]) -> dict[str, Any]:
        """A randomly jittered and (with probability `flip_probability`) mirrored copy of the item."""
        out = dict(item)
        if self.jitter is not None:
            pixels = (item["frame"] + 1) / 2
            out["frame"] = (self.jitter(pixels).clamp(0, 1) * 2 - 1).to(item["frame"].dtype)
        if self.flip_probability > 0 and torch.rand(()) < self.flip_probability:
            out = self.flip(out)
        return out


class WrappedDataset(Dataset):
    """A training dataset that wraps a plain one (`dataset`) item by item; `store` and `len` are the wrapped one's.

    `plain_dataset` unwraps any stack of them, for what must read the unchanged items (the final scores, the
    actions the normaliser fits on).
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    @property
    def store(self) -> Any:
        """The wrapped dataset's episode store (its files)."""
        return self.dataset.store

    def __len__(self) -> int:
        return len(self.dataset)

    def prepare(self) -> None:
        """One-off work before items are read (none here): `prepare_dataset` calls it on every wrapper of a stack,
        in the main process, before a loader's workers start."""


def prepare_dataset(dataset: Dataset) -> None:
    """Run `prepare()` on every `WrappedDataset` around `dataset`, innermost first."""
    wrappers = []
    while isinstance(dataset, WrappedDataset):
        wrappers.append(dataset)
        dataset = dataset.dataset
    for wrapper in reversed(wrappers):
        wrapper.prepare()


def plain_dataset(dataset: Dataset) -> Dataset:
    """`dataset` without any `WrappedDataset` around it."""
    while isinstance(dataset, WrappedDataset):
        dataset = dataset.dataset
    return dataset


class AugmentedDataset(WrappedDataset):
    """A dataset whose items pass through `augment`."""

    def __init__(self, dataset: Dataset, augment: FrameAugment) -> None:
        super().__init__(dataset)
        self.augment = augment

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.augment(self.dataset[index])
