"""Where vidar's own Hydra configs live: inside the wheel, or beside the package in a source checkout."""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parent


def config_dir() -> Path:
    """The folder holding train.yaml, backbone/, idm/ ... (vidar/conf in a wheel, conf/ in a checkout)."""
    for candidate in (PACKAGE / "conf", PACKAGE.parent / "conf"):
        if (candidate / "train.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"vidar's configs are missing: neither {PACKAGE / 'conf'} nor {PACKAGE.parent / 'conf'} exists")


def shipped_config(*parts: str):
    """One of vidar's shipped YAML files (e.g. `shipped_config("render", "sim.yaml")`), unresolved."""
    from omegaconf import OmegaConf

    return OmegaConf.load(config_dir().joinpath(*parts))
