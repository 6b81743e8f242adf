"""Score a trained IDM on every split by name (train, val, and the evaluation splits) into one summary."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from vidar.atomic import write_json
from vidar.embodiment import EmbodimentSpec
from vidar.idm.base import InverseDynamics
from vidar.idm.masks import hard_mask, mask_panel, save_mask_panel
from vidar.idm.metrics import action_metrics

log = logging.getLogger(__name__)


@torch.no_grad()
def split_metrics(model: InverseDynamics, dataset: Dataset, spec: EmbodimentSpec, batch_size: int) -> dict[str, Any]:
    """The paper's accuracy (and each half of it), L1 and per-joint L1 of `model` over every item of `dataset`.

    A masked model's figures also hold `mask_coverage`: the mean fraction of pixels its hard mask lets
    through to the regressor.
    """
    device = next(model.parameters()).device
    preds, targets, coverage = [], [], []
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
        output = model.infer(batch["frame"].to(device))
        preds.append(output.actions.cpu())
        targets.append(batch["action"].float())
        if "mask" in output.aux:
            coverage.append(hard_mask(output.aux).mean(dim=(1, 2, 3)).cpu())
    metrics = action_metrics(torch.cat(preds), torch.cat(targets), spec.gripper_indices,
                             tolerances=spec.tolerances.tolist())
    return {
        "items": len(dataset), "accuracy": float(metrics["accuracy"]),
        "accuracy_joints": float(metrics["accuracy/joints"]), "accuracy_grippers": float(metrics["accuracy/grippers"]),
        "l1": float(metrics["l1"]),
        "l1_per_joint": {name: float(metrics[f"l1/{i}"]) for i, name in enumerate(spec.action_names)},
        **({"mask_coverage": float(torch.cat(coverage).mean())} if coverage else {}),
    }


@torch.no_grad()
def write_mask_pictures(model: InverseDynamics, splits: dict[str, Dataset], folder: Path, frames: int = 4) -> list[Path]:
    """`folder/final_<split>.png` for a masked model: `frames` items spread evenly over each split, each a
    row of input | soft mask | masked input. Nothing for a model without a mask."""
    device = next(model.parameters()).device
    written = []
    for name, dataset in splits.items():
        if len(dataset) == 0:
            continue
        picks = torch.linspace(0, len(dataset) - 1, min(frames, len(dataset))).round().long().unique()
        batch = torch.stack([dataset[int(i)]["frame"] for i in picks]).to(device)
        aux = model.infer(batch).aux
        if "mask" not in aux:
            return []
        written.append(save_mask_panel(mask_panel(batch, aux), folder / f"final_{name}.png"))
    return written


def write_idm_summary(
    model: InverseDynamics, splits: dict[str, Dataset], spec: EmbodimentSpec, path: Path, ident: dict[str, str],
    batch_size: int = 64,
) -> dict[str, Any]:
    """Write `path` (idm/metrics.json): metrics under `splits.<name>`, and the headline split's at the top;
    for a masked model also each split's mask picture, `masks/final_<split>.png` beside it.

    The headline split is `val` (held-out target episodes) when there is one, else `train`; its
    figures are repeated at the top level, so readers of one split need not know the others.
    """
    results = {name: split_metrics(model, dataset, spec, batch_size) for name, dataset in splits.items()}
    headline = "val" if "val" in results else "train"
    if headline == "train":
        log.warning("no validation episodes (data.val_episodes=0): the headline of %s is the training split", path)
    summary = {"split": headline, "idm": ident["name"], "params": json.loads(ident["params"]),
               **results[headline], "splits": results}
    write_json(path, summary)
    for name, r in results.items():
        coverage = f", mask coverage {r['mask_coverage']:.3f}" if "mask_coverage" in r else ""
        log.info("IDM on %s: accuracy %.3f, L1 %.4f over %d frames%s", name, r["accuracy"], r["l1"], r["items"],
                 coverage)
    for picture in write_mask_pictures(model, splits, path.parent / "masks"):
        log.info("wrote %s", picture)
    return summary
