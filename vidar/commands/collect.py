"""`python -m vidar collect task=transfer_cube episodes=50 out=DIR`: scripted demonstrations as HDF5 episodes."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

log = logging.getLogger(__name__)

def collect(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Collect (or resume collecting) `cfg.episodes` expert episodes into `cfg.out`; returns the summary."""
    from vidar.sim.collect import collect_episodes

    out = Path(str(cfg.out)).expanduser()
    summary = collect_episodes(
        cfg.task, out, episodes=cfg.episodes, split=cfg.split, seed=cfg.seed, height=cfg.height, width=cfg.width,
        frame_stride=cfg.frame_stride, instruction=cfg.get("instruction"), max_attempts=cfg.max_attempts,
        progress=cfg.progress,
    )
    print(f"{summary['episodes']} {cfg.task} episodes in {out} ({summary['failures']} failed seeds; "
          f"{summary['wall_time_s']:.1f} s in all)")
    return summary
