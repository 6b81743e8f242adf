"""Why the IDMs read unseen-background frames wrong: the same robot states on the clean and the unseen background.

For --episodes seeds of the `unseen_background` split (from --seed, 600 as data.idm_eval's held-out
split), the scripted expert runs once, and at every 5th step (10 Hz, as the IDMs were trained) the same
physics state is rendered twice: in the split's scene and in the clean scene. The two scenes share lights
and cameras and differ only in the table and the floor, so the two renders differ only where background
is seen. Frames blended as clean + alpha * (unseen - clean), for each alpha of --alphas (0: the clean
scene, 1: the unseen one), are written as HDF5 episodes (ROOT/alpha_<a>/) and read back through the data
pipeline the IDMs train on (FrameDataset: the unified frame, resized). Every IDM run of --runs is scored
on each alpha: the paper's accuracy and L1, and for a masked IDM the fraction of background pixels
(where the two renders differ) and of the other pixels its hard mask lets through.

Writes ROOT/background.md (the table), ROOT/background.png (accuracy and L1 against alpha) and
ROOT/masks_<run>.png for masked IDMs (one frame at every alpha: input | soft mask | masked input).

Run: python bench/idm_background.py --root /work/exp/idm_background \
        --runs resnet=/work/exp/idm_regime/runs/resnet_72x64 midm=/work/exp/midm
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from vidar.data.clips import FrameDataset
from vidar.embodiment import get_embodiment
from vidar.data.episode import Episode
from vidar.data.hdf5 import list_episodes, write_episode
from vidar.idm.masks import hard_mask, mask_panel, save_mask_panel
from vidar.idm.metrics import action_metrics
from vidar.runs import load_idm
from vidar.sim.env import CAMERAS, FPS, TASKS, AlohaSim
from vidar.sim.experts import expert_joint_trajectory
from vidar.sim.scene import apply_scene, sample_scene

FRAME_STRIDE = 5
BACKGROUND_THRESHOLD = 0.02  # |unseen - clean| in model range [-1, 1] above which a pixel shows background


def record_both(task: str, seed: int, height: int, width: int) -> tuple[Episode, Episode]:
    """The expert's episode of `seed` rendered in the unseen_background scene and, state by state, the clean one."""
    trajectory = expert_joint_trajectory(task, seed)
    sim = AlohaSim(task, "unseen_background", height, width, cameras=CAMERAS, max_steps=len(trajectory))
    obs = sim.reset(seed, render=True)
    clean_scene = sample_scene("clean", seed)
    unseen = {cam: [] for cam in CAMERAS}
    clean = {cam: [] for cam in CAMERAS}
    qpos, actions = [], []
    for t, action in enumerate(trajectory):
        if t % FRAME_STRIDE == 0:
            apply_scene(sim.physics, clean_scene)
            clean_images = sim.render()
            apply_scene(sim.physics, sim.scene)
            for cam in CAMERAS:
                unseen[cam].append(obs.images[cam])
                clean[cam].append(clean_images[cam])
            qpos.append(obs.qpos)
            actions.append(action)
        obs = sim.step(action, render=(t + 1) % FRAME_STRIDE == 0 and t + 1 < len(trajectory))
    sim.close()

    def episode(views: dict[str, list[np.ndarray]]) -> Episode:
        return Episode(views={c: np.stack(v) for c, v in views.items()}, qpos=np.stack(qpos).astype(np.float32),
                       action=np.stack(actions).astype(np.float32), instruction=TASKS[task], embodiment="aloha",
                       fps=FPS / FRAME_STRIDE)

    return episode(unseen), episode(clean)


def blend(unseen: Episode, clean: Episode, alpha: float) -> Episode:
    """clean + alpha * (unseen - clean), view by view, as uint8."""
    views = {c: np.clip(np.rint(clean.views[c] + alpha * (unseen.views[c].astype(np.float32) - clean.views[c])),
                        0, 255).astype(np.uint8) for c in clean.views}
    return Episode(views=views, qpos=clean.qpos, action=clean.action, instruction=clean.instruction,
                   embodiment=clean.embodiment, fps=clean.fps)


def collect(root: Path, task: str, seed: int, episodes: int, alphas: list[float], height: int, width: int) -> None:
    """ROOT/alpha_<a>/episode_<i>.hdf5 for every alpha (episodes already there are kept)."""
    for i in range(episodes):
        paths = [root / f"alpha_{a:g}" / f"episode_{i}.hdf5" for a in alphas]
        if all(p.is_file() for p in paths):
            continue
        unseen, clean = record_both(task, seed + i, height, width)
        for alpha, path in zip(alphas, paths):
            path.parent.mkdir(parents=True, exist_ok=True)
            write_episode(path, blend(unseen, clean, alpha))
        print(f"seed {seed + i}: rendered on both backgrounds", flush=True)


@torch.no_grad()
def score(model, datasets: dict[float, FrameDataset], gripper_indices, batch_size: int = 64) -> list[dict]:
    """Accuracy and L1 at each alpha; for a masked IDM also the mask's coverage of background / other pixels."""
    rows = []
    clean_frames = torch.cat([b["frame"] for b in DataLoader(datasets[0.0], batch_size=batch_size)])
    unseen_frames = torch.cat([b["frame"] for b in DataLoader(datasets[1.0], batch_size=batch_size)])
    background = ((unseen_frames - clean_frames).abs().amax(dim=1, keepdim=True) > BACKGROUND_THRESHOLD).float()
    for alpha, dataset in datasets.items():
        preds, targets, masks = [], [], []
        for batch in DataLoader(dataset, batch_size=batch_size):
            output = model.infer(batch["frame"])
            preds.append(output.actions)
            targets.append(batch["action"].float())
            if "mask" in output.aux:
                masks.append(hard_mask(output.aux))
        metrics = action_metrics(torch.cat(preds), torch.cat(targets), gripper_indices)
        change = (unseen_frames - clean_frames).abs() * background  # per channel, 0..2 in model range
        row = {"alpha": alpha, "accuracy": float(metrics["accuracy"]), "l1": float(metrics["l1"]),
               "background_share": float(background.mean()),
               "background_change": float(alpha * 127.5 * change.sum() / (3 * background.sum()).clamp(min=1))}
        if masks:
            mask = torch.cat(masks)
            row["mask_background"] = float((mask * background).sum() / background.sum().clamp(min=1))
            row["mask_other"] = float((mask * (1 - background)).sum() / (1 - background).sum().clamp(min=1))
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/work/exp/idm_background"))
    parser.add_argument("--runs", nargs="+", required=True, help="NAME=RUN_FOLDER of trained IDMs")
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--seed", type=int, default=600, help="first unseen_background seed")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--alphas", default="0,0.1,0.2,0.3,0.5,0.75,1")
    parser.add_argument("--height", type=int, default=120, help="per-camera render size (the training episodes')")
    parser.add_argument("--width", type=int, default=160)
    args = parser.parse_args()
    alphas = sorted({0.0, 1.0, *(float(a) for a in args.alphas.split(","))})
    root = args.root.resolve()
    collect(root, args.task, args.seed, args.episodes, alphas, args.height, args.width)
    table = ["| IDM | run | alpha | mean change of background pixels (0-255) | accuracy | L1 | "
             "mask on background pixels | mask on other pixels |", "|---|---|---|---|---|---|---|---|"]
    curves: dict[str, list[dict]] = {}
    for spec in args.runs:
        name, run = spec.split("=", 1)
        model, cfg = load_idm(run, device="cpu")
        datasets = {a: FrameDataset(list_episodes(root / f"alpha_{a:g}"), cfg.data.height, cfg.data.width)
                    for a in alphas}
        rows = curves[name] = score(model, datasets, get_embodiment(cfg.data.embodiment).gripper_indices)
        for r in rows:
            masked = [f"{100 * r[k]:.1f}%" if k in r else "-" for k in ("mask_background", "mask_other")]
            table.append(f"| {name} | {run} | {r['alpha']:g} | {r['background_change']:.1f} | "
                         f"{100 * r['accuracy']:.1f}% | {r['l1']:.4f} | "
                         f"{' | '.join(masked)} |")
        if "mask_background" in rows[0]:  # one mid-episode frame at every alpha, with the mask it gets
            item = len(datasets[0.0]) // 2 + 20
            frames = torch.stack([datasets[a][item]["frame"] for a in alphas])
            panel = F.interpolate(mask_panel(frames, model.infer(frames).aux), scale_factor=3, mode="nearest")
            save_mask_panel(panel, root / f"masks_{name}.png")
    share = next(iter(curves.values()))[0]["background_share"]
    (root / "background.md").write_text("\n".join(table) + f"\n\nbackground pixels (the renders differ by more "
                                        f"than {BACKGROUND_THRESHOLD} in [-1, 1]): {100 * share:.1f}% of the frame\n")
    plot(curves, root / "background.png")
    print((root / "background.md").read_text())


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    """Accuracy and L1 of each IDM against alpha."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, rows in curves.items():
        alphas = [r["alpha"] for r in rows]
        axes[0].plot(alphas, [r["accuracy"] for r in rows], "o-", label=name)
        axes[1].plot(alphas, [r["l1"] for r in rows], "o-", label=name)
    for ax, label in zip(axes, ("accuracy", "L1 error")):
        ax.set_xlabel("alpha (0: clean background, 1: unseen background)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    fig.suptitle("the same robot states, background pixels blended: clean + alpha * (unseen - clean)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
