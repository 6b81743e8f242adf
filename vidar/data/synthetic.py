"""Synthetic ALOHA-like episodes rendered with numpy, whose frames determine the joint state."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vidar.embodiment import ALOHA, get_embodiment
from vidar.data.episode import Episode
from vidar.data.hdf5 import write_episode

log = logging.getLogger(__name__)

FPS = ALOHA.control_hz  # the synthetic episodes are ALOHA-shaped (14 actions, three views)
_ARM_COLOURS = (np.array([220.0, 60.0, 50.0]), np.array([50.0, 90.0, 230.0]))
_GRIPPER_COLOURS = (np.array([250.0, 220.0, 40.0]), np.array([40.0, 230.0, 120.0]))


def synthetic_trajectory(seed: int, num_steps: int) -> np.ndarray:
    """Smooth random qpos float32 [T,14]: joints as sums of sinusoids, grippers in [0,1]."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_steps) / FPS
    qpos = np.empty((num_steps, 14), dtype=np.float64)
    for j in range(14):
        amp = rng.uniform(0.05, 0.25, 3)
        freq = rng.uniform(0.1, 0.8, 3)
        phase = rng.uniform(0.0, 2 * np.pi, 3)
        wave = (amp[:, None] * np.sin(2 * np.pi * freq[:, None] * t + phase[:, None])).sum(0)
        if j in (6, 13):
            qpos[:, j] = np.clip(0.5 + wave / (2 * amp.sum()), 0.0, 1.0)
        else:
            qpos[:, j] = rng.uniform(-0.3, 0.3) + wave
    return qpos.astype(np.float32)


def _unit(q: np.ndarray) -> np.ndarray:
    """Map a joint angle (about [-1.2, 1.2] rad) to [0, 1]."""
    return np.clip((q + 1.2) / 2.4, 0.0, 1.0)


def _paint(img: np.ndarray, colour: np.ndarray, cx, cy, hx, hy) -> None:
    """Alpha-blend antialiased rectangles (centre cx,cy, half sizes hx,hy in pixels, each [T]) into img [T,H,W,3]."""
    _, h, w, _ = img.shape
    xs = np.arange(w) + 0.5
    ys = np.arange(h) + 0.5
    ax = np.clip(np.asarray(hx)[:, None] - np.abs(xs[None] - np.asarray(cx)[:, None]) + 0.5, 0.0, 1.0)
    ay = np.clip(np.asarray(hy)[:, None] - np.abs(ys[None] - np.asarray(cy)[:, None]) + 0.5, 0.0, 1.0)
    alpha = (ay[:, :, None] * ax[:, None, :])[..., None]
    img *= 1.0 - alpha
    img += alpha * colour


def _background(style: int, view: int, num_steps: int, height: int, width: int) -> np.ndarray:
    """A static textured background float32 [T,H,W,3] set by `style` (and the view)."""
    rng = np.random.default_rng([style, view])
    base = rng.uniform(60.0, 190.0, 3)
    yy, xx = np.meshgrid(np.arange(height) / height, np.arange(width) / width, indexing="ij")
    angle, freq = rng.uniform(0, np.pi), rng.uniform(2.0, 6.0)
    stripes = np.sin(2 * np.pi * freq * (np.cos(angle) * xx + np.sin(angle) * yy))
    texture = 18.0 * stripes[..., None] * rng.uniform(0.5, 1.0, 3) + rng.normal(0.0, 4.0, (height, width, 3))
    frame = np.clip(base + texture, 0, 255).astype(np.float32)
    return np.repeat(frame[None], num_steps, axis=0)


def render_views(qpos: np.ndarray, height: int = 48, width: int = 64, style: int = 0) -> dict[str, np.ndarray]:
    """Render the top and wrist views (uint8 [T,H,W,3]) of a synthetic qpos trajectory."""
    t = qpos.shape[0]
    u = _unit(qpos)
    top = _background(style, 0, t, height, width)
    half = width / 2
    views = {}
    for arm in (0, 1):
        j = 7 * arm
        x0 = arm * half
        size = (0.05 + 0.1 * u[:, j + 2]) * height
        cx, cy = x0 + (0.15 + 0.7 * u[:, j]) * half, (0.15 + 0.55 * u[:, j + 1]) * height
        _paint(top, _ARM_COLOURS[arm], cx, cy, size, size)
        grip = qpos[:, j + 6] * 0.4 * half
        bar_y, bar_h = np.full(t, 0.9 * height), np.full(t, 0.04 * height)
        _paint(top, _GRIPPER_COLOURS[arm], x0 + 0.1 * half + grip, bar_y, grip, bar_h)
        wrist = _background(style, 1 + arm, t, height, width)
        size = (0.08 + 0.12 * u[:, j + 3]) * height
        cx, cy = (0.15 + 0.7 * u[:, j + 4]) * width, (0.15 + 0.55 * u[:, j + 5]) * height
        _paint(wrist, _ARM_COLOURS[arm], cx, cy, size, size)
        grip = qpos[:, j + 6] * 0.4 * width
        _paint(wrist, _GRIPPER_COLOURS[arm], 0.1 * width + grip, bar_y, grip, 1.25 * bar_h)
        views[("left_wrist", "right_wrist")[arm]] = np.clip(wrist + 0.5, 0, 255).astype(np.uint8)
    cams = get_embodiment("aloha").camera_names
    views[cams[0]] = np.clip(top + 0.5, 0, 255).astype(np.uint8)
    return {name: views[name] for name in cams}


def make_synthetic_episode(
    seed: int,
    num_steps: int = 100,
    height: int = 48,
    width: int = 64,
    style: int = 0,
    instruction: str = "move the two arms",
) -> Episode:
    """A synthetic ALOHA episode: smooth qpos, rendered views, action[t] = qpos[t+1] (last repeats)."""
    qpos = synthetic_trajectory(seed, num_steps)
    action = np.concatenate([qpos[1:], qpos[-1:]], axis=0)
    qvel = np.gradient(qpos, 1.0 / FPS, axis=0).astype(np.float32) if num_steps > 1 else np.zeros_like(qpos)
    views = render_views(qpos, height, width, style)
    return Episode(views=views, qpos=qpos, action=action, instruction=instruction, fps=FPS, qvel=qvel).validate()


def ensure_synthetic_dataset(
    root: str | Path,
    episodes: int = 8,
    num_steps: int = 100,
    seed: int = 0,
    style: int = 0,
    instruction: str = "move the two arms",
    height: int = 48,
    width: int = 64,
) -> list[Path]:
    """Write the missing `episode_{i:04d}.hdf5` files of a synthetic dataset in `root`; return all of them."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    paths = [root / f"episode_{i:04d}.hdf5" for i in range(episodes)]
    missing = [i for i, p in enumerate(paths) if not p.exists()]
    for i in missing:
        episode_seed = int(np.random.SeedSequence([seed, style, i]).generate_state(1)[0])
        episode = make_synthetic_episode(episode_seed, num_steps, height, width, style, instruction)
        write_episode(paths[i], episode, compress=False)
    if missing:
        log.info("wrote %d synthetic episodes to %s (%d already there)", len(missing), root, episodes - len(missing))
    return paths
