"""A trained run, loaded back: its config, the weights of a video stage, its IDM, on a device.

A run is the folder `python -m vidar train` writes (`config.yaml` from the start of training,
`video/<stage>/weights.safetensors` and `idm/weights.safetensors` when a stage is done, and
`checkpoints/last.ckpt` while it runs). `generate`, `eval` and the policies load runs through this
module; it is library code, below the commands.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from omegaconf import DictConfig, OmegaConf

from vidar import builders
from vidar.errors import ConfigError
from vidar.training.settings import Optim, VideoSettings
from vidar.typed import as_mapping, typed
from vidar.checkpoints import (LAST, WEIGHTS, check_checkpoint, checkpoint_metadata, checkpoint_weights, load_weights,
                               read_run_config)

if TYPE_CHECKING:
    from vidar.embodiment import EmbodimentSpec
    from vidar.idm.base import InverseDynamics
    from vidar.video.cache import EncodingCache
    from vidar.video.module import VideoDiffusionModule
    from vidar.video.state import StateEncoder

log = logging.getLogger(__name__)


def identity(node: DictConfig) -> dict[str, str]:
    """What a set of weights belongs to: the plugin name and its params (see `checkpoints.same_model`)."""
    return {"name": str(node.name), "params": json.dumps(builders.plain(node.get("params")) or {}, sort_keys=True)}


def resolve_device(name: str | torch.device | None) -> torch.device:
    """`auto` (or null): cuda when available, else cpu."""
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def video_module(video: VideoSettings, optim: Optim, fps: float, backbone,
                 encoding_cache: EncodingCache | None = None, lr_decay: str = "constant",
                 state_encoder: StateEncoder | None = None, lr_cooldown: float = 0.2) -> VideoDiffusionModule:
    """The shared video LightningModule of a run: the `video` settings, an optimizer and its decay after the
    warm-up, the clips' frame rate, and the state encoder when G conditions on the joint state."""
    from vidar.video.module import VideoDiffusionModule

    return VideoDiffusionModule(
        backbone, lr=optim.lr, warmup_steps=optim.warmup_steps, weight_decay=optim.weight_decay, lr_decay=lr_decay,
        lr_cooldown=lr_cooldown,
        timestep_sampler=video.timestep_sampler, timestep_shift=video.timestep_shift, logit_mean=video.logit_mean,
        logit_std=video.logit_std, text_dropout=video.text_dropout, guidance_scale=video.guidance_scale,
        sample_steps=video.sample_steps, sample_shift=video.sample_shift, fps=fps, val_samples=video.val_samples,
        sampler=video.sampler, encoding_cache=encoding_cache, state_encoder=state_encoder,
    )


def read_config(run: str | Path, option: str = "run", pretrained: str | None = None) -> DictConfig:
    """A run's config; `pretrained` replaces `backbone.pretrained` (weights folders move between machines)."""
    cfg = read_run_config(Path(str(run)).expanduser(), option)
    if pretrained:
        if "pretrained" not in cfg.backbone:
            raise ConfigError(f"backbone={cfg.backbone.name} of {run} takes no `pretrained` folder")
        OmegaConf.update(cfg, "backbone.pretrained", str(pretrained))
    return cfg


def video_stage_weights(run: Path, cfg: DictConfig, stage: str | None = None) -> Path:
    """The weights of a video stage (the run's last stage by default): its safetensors when the stage is done,
    else its latest Lightning checkpoint (a run still training can be evaluated)."""
    stages = list((cfg.get("stage") or {}).keys())
    name = stage or (stages[-1] if stages else None)
    folder = run / "video" / str(name)
    for candidate in (folder / WEIGHTS, folder / LAST):  # last.ckpt: a file, or a sharded strategy's folder
        if candidate.exists():
            return candidate
    finished = [s for s in stages if (run / "video" / s / WEIGHTS).is_file() or (run / "video" / s / LAST).exists()]
    raise ConfigError(f"{folder} holds neither {WEIGHTS} nor {LAST}; video stages of {run} with weights: "
                      f"{finished or 'none'} (train them: python -m vidar train target=video hydra.run.dir={run})")


def load_into(module: torch.nn.Module, path: Path, node: DictConfig) -> None:
    """Load stage weights (safetensors) or the weights of a Lightning checkpoint (a file or a sharded folder),
    checking what model they are."""
    if path.suffix == ".safetensors":
        load_weights(module, path, identity(node))
        return
    checkpoint = checkpoint_metadata(path)  # read once: for the identity check and (files, DeepSpeed) the weights
    step = check_checkpoint(path, identity(node), checkpoint, module)
    module.load_state_dict(checkpoint_weights(path, module, checkpoint), strict=True)
    log.info("loaded %s, a stage still training (step %d)", path, step)


def load_video(run: str | Path, stage: str | None = None, device: str | torch.device | None = "auto",
               dtype: torch.dtype | None = None, pretrained: str | None = None,
               ) -> tuple[VideoDiffusionModule, DictConfig]:
    """The video model of a run (its LightningModule, in eval mode, on `device`) and the run's config."""
    run = Path(str(run)).expanduser()
    cfg = read_config(run, "run", pretrained)
    weights = video_stage_weights(run, cfg, stage)
    module = video_model(run, cfg)
    load_into(module, weights, cfg.backbone)
    module.to(resolve_device(device))
    if dtype is not None:
        module.to(dtype)
    return module.eval(), cfg


def video_model(run: str | Path, cfg: DictConfig) -> VideoDiffusionModule:
    """The video model a run's config describes, freshly initialised (its frozen parts, e.g. a latent backbone's
    autoencoder, loaded as the backbone builds them); `load_video` loads a stage's weights into it."""
    # only the keys the module needs: a run saved before vidar had other train keys (e.g. `bc`) still loads, and
    # one saved before `video.state_conditioning` trained without it
    video = typed(VideoSettings, {"state_conditioning": False, **as_mapping(cfg.video)}, "video")
    optim = typed(Optim, as_mapping(cfg.backbone.get("optim")), "backbone.optim")
    backbone = builders.build_backbone(cfg.backbone)
    state = None
    if video.state_conditioning:  # its statistics are buffers of the weights load_video loads
        from vidar.video.state import StateEncoder, text_token_dim

        state = StateEncoder(run_embodiment(run, cfg).state_dim, text_token_dim(backbone))
    return video_module(video, optim, cfg.data.fps, backbone, state_encoder=state)


def load_idm(run: str | Path, device: str | torch.device | None = "auto") -> tuple[InverseDynamics, DictConfig]:
    """The trained IDM of a run (idm/weights.safetensors, else its latest checkpoint) and the run's config."""
    from vidar.idm.module import IDMModule

    run = Path(str(run)).expanduser()
    cfg = read_config(run, "policy.run")
    folder = run / "idm"
    weights = next((p for p in (folder / WEIGHTS, folder / LAST) if p.exists()), None)
    if weights is None:
        raise ConfigError(f"{folder / WEIGHTS} does not exist; train the IDM first: python -m vidar train "
                          f"target=idm hydra.run.dir={run}")
    spec = run_embodiment(run, cfg)
    model = builders.build_idm(cfg.idm, spec)
    if model.action_dim != spec.action_dim:
        raise ConfigError(f"the IDM of {run} predicts {model.action_dim} actions but the run's embodiment "
                          f"{spec.name!r} has {spec.action_dim}; its {EMBODIMENT_RECORD} and config.yaml disagree")
    module = IDMModule(model, gripper_indices=spec.gripper_indices, tolerances=spec.tolerances.tolist())
    load_into(module, weights, cfg.idm)
    model.to(resolve_device(device)).eval()
    return model, cfg


EMBODIMENT_RECORD = "embodiment.json"
"""The target embodiment a run trained for (its spec, `EmbodimentSpec.to_dict`), written at the start of training."""


def run_embodiment(run: str | Path, cfg: DictConfig | None = None) -> EmbodimentSpec:
    """The embodiment a run's IDM and policies act for: its embodiment.json, else (runs from before the record)
    the registered embodiment its config names."""
    from vidar.embodiment import get_embodiment, spec_from_dict

    run = Path(str(run)).expanduser()
    record = run / EMBODIMENT_RECORD
    if record.is_file():
        try:
            return spec_from_dict(json.loads(record.read_text()))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{record} is not readable JSON ({exc}); restore it from the run's config with the "
                              "same data, or retrain") from None
    cfg = cfg if cfg is not None else read_config(run)
    name = cfg.data.get("embodiment")
    return get_embodiment("aloha" if name in (None, "auto") else name)


def has_idm(run: str | Path) -> bool:
    """Whether a run folder holds IDM weights (finished or in progress)."""
    folder = Path(str(run)).expanduser() / "idm"
    return (folder / WEIGHTS).is_file() or (folder / LAST).exists()
