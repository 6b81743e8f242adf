"""Building the Vidar policy: from a run's video model and IDM (`policy=vidar policy.run=RUN`), or from live
models (the training callback)."""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig

from vidar import builders
from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError
from vidar.policies.base import Policy
from vidar.policies.frames import FrameDecoder
from vidar.policies.vidar.policy import VidarPolicy
from vidar.policies.vidar.settings import VidarSettings


def from_parts(module, idm: torch.nn.Module, data: DictConfig, node: DictConfig | dict,
               embodiment: str | EmbodimentSpec | None = None, run: str | Path | None = None) -> VidarPolicy:
    """A VidarPolicy over a live video module and IDM (the training callback), or ones loaded from runs.

    `data` is the video run's data node (clip rate, frame size); `node` the policy settings (`VidarSettings`:
    the keys of conf/policy/vidar.yaml, the others from that file); `embodiment` the robot it acts for (the
    IDM's run's; by default the one data.embodiment names, `auto` being the simulator's); `run` the run the
    video model belongs to, for a reranker that reads a trained part of it (`progress`).
    """
    settings = VidarSettings.from_node(node)
    settings.check_mode()
    pipeline = module.pipeline(steps=settings.steps, guidance_scale=settings.guidance_scale, shift=settings.shift,
                               sampler=settings.sampler, max_batch=settings.max_batch, precision=settings.precision,
                               eta=settings.eta)
    decoder = FrameDecoder(idm, precision=settings.idm_precision)
    return VidarPolicy(
        pipeline, decoder, builders.build_test_time_reranker(settings.reranker, None if run is None else str(run)),
        height=data.height, width=data.width, num_frames=settings.num_frames or data.num_frames, fps=data.fps,
        candidates=settings.candidates, mode=settings.mode, replan_every=settings.replan_every, seed=settings.seed,
        smooth_frames=settings.smooth_frames,
        embodiment=embodiment if embodiment is not None else simulator_default(data.get("embodiment")),
    )


def simulator_default(name: str | None) -> str:
    """The embodiment a policy evaluated in the simulator acts for when the config says `auto`: the simulator's."""
    from vidar.embodiment import SIMULATOR

    return SIMULATOR if name in (None, "auto") else str(name)


def build(node: DictConfig) -> Policy:
    """policy=vidar policy.run=RUN [policy.idm_run=RUN2]: the run's video model and IDM (or another run's)."""
    from vidar.runs import has_idm, load_idm, load_video, run_embodiment

    settings = VidarSettings.from_node(node)
    if not settings.run:
        raise ConfigError("policy=vidar needs policy.run=RUN, a `python -m vidar train` run with a trained video "
                          "model (video/<stage>/weights.safetensors); policy.idm_run=RUN2 takes the IDM of another run")
    settings.check_mode()
    idm_run = settings.idm_run or settings.run
    if not has_idm(idm_run):
        raise ConfigError(f"{Path(str(idm_run)) / 'idm'} holds no trained IDM; train one (python -m vidar train "
                          f"target=idm hydra.run.dir={idm_run}) or name another run with policy.idm_run=RUN")
    module, cfg = load_video(settings.run, settings.stage, settings.device, pretrained=settings.pretrained)
    idm, idm_cfg = load_idm(idm_run, settings.device)
    if (idm_cfg.data.height, idm_cfg.data.width) != (cfg.data.height, cfg.data.width):
        raise ConfigError(f"the IDM of {idm_run} reads {idm_cfg.data.height}x{idm_cfg.data.width} frames but the "
                          f"video model of {settings.run} imagines {cfg.data.height}x{cfg.data.width}; "
                          "use runs of one size")
    return from_parts(module, idm, cfg.data, node, run_embodiment(idm_run, idm_cfg), run=settings.run)
