"""An episode generator the plugin adds (`data.generate.kind: so101_noise`): SO-101 episodes of random frames
and a slow random walk of the joints, written as ACT HDF5 files. A stand-in for another simulator's demos."""

from pathlib import Path

import numpy as np

from vidar.data.episode import Episode
from vidar.data.hdf5 import write_episode
from vidar.embodiment import get_embodiment


def write_noise_episodes(root, episodes: int = 2, steps: int = 20, seed: int = 0, height: int = 24,
                         width: int = 32) -> list[Path]:
    """Write `episodes` episodes of `steps` steps into `root` (those already there are kept)."""
    spec = get_embodiment("so101")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(int(episodes)):
        path = root / f"episode_{i:04d}.hdf5"
        if not path.exists():
            joints = np.cumsum(rng.normal(0, 1, (steps, spec.action_dim)), axis=0).astype(np.float32)
            views = {c.name: rng.integers(0, 255, (steps, height, width, 3), dtype=np.uint8) for c in spec.cameras}
            write_episode(path, Episode(views=views, qpos=joints, action=joints, instruction="wave the arm",
                                        embodiment="so101", fps=spec.control_hz, sim=False))
        paths.append(path)
    return paths
