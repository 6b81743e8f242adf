"""`python -m vidar export run=RUN`: a trained video model as a diffusers-format folder."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig


def export(cfg: DictConfig, run_dir: Path) -> Path:
    """Write the run's (fine-tuned) backbone where `backbone.pretrained` and diffusers can load it."""
    from vidar.backbones.diffusers_common import DiffusersBackbone
    from vidar.errors import ConfigError
    from vidar.runs import load_video

    module, train_cfg = load_video(cfg.run, cfg.stage, device="cpu", pretrained=cfg.get("pretrained"))
    backbone = module.backbone
    if not isinstance(backbone, DiffusersBackbone):
        raise ConfigError(f"backbone={train_cfg.backbone.name} has no diffusers format to export; its weights are "
                          f"the run's video/<stage>/weights.safetensors")
    out = Path(cfg.out).expanduser() if cfg.get("out") else run_dir
    source = train_cfg.backbone.get("pretrained")
    folder = backbone.export_pretrained(out, source)
    print(f"vidar export: {train_cfg.backbone.name} of {cfg.run} written to {folder} "
          f"(load it with backbone.pretrained={folder})")
    return folder
