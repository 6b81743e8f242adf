"""`python -m vidar convert src=DIR out=DIR`: episodes between ACT HDF5 and LeRobot's format, both ways."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from vidar.atomic import write_json
from vidar.nodes import plain


def convert(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Convert cfg.src into the new folder cfg.out; the summary goes to <run_dir>/convert.json."""
    from vidar.data.convert import convert as convert_dataset

    summary = convert_dataset(
        cfg.src, cfg.out, to=cfg.get("to"), instruction=cfg.get("instruction"), embodiment=cfg.embodiment,
        fps=cfg.get("fps"), part_steps=cfg.part_steps, **plain(cfg.lerobot),
    )
    write_json(run_dir / "convert.json", summary)
    print(f"vidar convert: {summary['episodes']} episodes ({summary['steps']} steps) of {summary['src']} "
          f"({summary['from']}) written to {summary['out']} ({summary['to']})")
    return summary
