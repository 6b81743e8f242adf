"""`python -m vidar generate run=RUN`: K imagined videos from an episode's first observation, reranked."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from vidar import builders
from vidar.atomic import write_json
from vidar.embodiment import get_embodiment
from vidar.data.episode_ref import EpisodeRef
from vidar.data.formats import as_episode
from vidar.data.observation import build_prompt, unified_frame
from vidar.data.sources import target_episodes
from vidar.errors import ConfigError
from vidar.policies.frames import FrameDecoder
from vidar.rerank.base import Candidates, checked_ranking
from vidar.runs import has_idm, load_idm, load_video, video_stage_weights
from vidar.video.io import to_uint8_frames, write_mp4, write_strip

log = logging.getLogger(__name__)


def conditioning_episode(episode: int | str | None, data: DictConfig) -> EpisodeRef:
    """The episode whose first frame conditions the videos: an HDF5 file, or the index of a target episode."""
    if episode is None or isinstance(episode, int):
        episodes = target_episodes(data)
        index = episode or 0
        if not 0 <= index < len(episodes):
            raise ConfigError(f"episode={index} is out of range: the run's target data holds {len(episodes)} "
                              f"episodes (0-{len(episodes) - 1})")
        return episodes[index]
    return as_episode(Path(str(episode)).expanduser())


def generate(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Write K candidate videos (mp4 + PNG strip), their scores and the chosen index into `run_dir`."""
    run = Path(cfg.run).expanduser()
    module, train_cfg = load_video(run, cfg.stage, cfg.device, pretrained=cfg.get("pretrained"))
    d = train_cfg.data
    source = conditioning_episode(cfg.episode, d)
    episode = source.read(instruction=cfg.instruction or d.get("instruction"), frames=[0])
    spec = episode.spec or get_embodiment(episode.embodiment)
    first = unified_frame({name: view[:1] for name, view in episode.views.items()}, spec, d.height, d.width)
    instruction = cfg.instruction or episode.instruction
    prompt = build_prompt(spec, instruction, episode.present)
    seeds = [cfg.seed + k for k in range(cfg.samples)]
    pipeline = module.pipeline(steps=cfg.steps, guidance_scale=cfg.guidance_scale, shift=cfg.shift,
                               sampler=cfg.get("sampler"), max_batch=cfg.get("max_batch"))
    device = next(module.parameters()).device
    states = None
    if pipeline.uses_state:  # a model trained with video.state_conditioning: the joint state at the first frame
        if episode.qpos is None:
            raise ConfigError(f"the video model of {run} conditions on the joint state, and episode {source.label} "
                              f"stores none; condition on an episode with qpos")
        states = torch.as_tensor(np.asarray(episode.qpos[:1], dtype=np.float32)).to(device)
    videos = pipeline(first.to(device), [prompt], num_frames=cfg.num_frames or d.num_frames, seeds=seeds,
                      states=states)[0].cpu()

    ranking, reranker = None, builders.build_test_time_reranker(cfg.get("reranker"), str(run))
    if reranker is not None and len(seeds) > 1:
        idm_run = cfg.get("idm_run") or run
        decoder = FrameDecoder(load_idm(idm_run, device)[0]) if has_idm(idm_run) else None
        ranking = checked_ranking(reranker, Candidates(videos, first[0], instruction, d.fps, spec, decode=decoder))
    outputs = []
    for seed, video in zip(seeds, videos):
        frames = to_uint8_frames(video)
        outputs.append(str(write_mp4(run_dir / f"sample_seed{seed}.mp4", frames, d.fps)))
        write_strip(run_dir / f"sample_seed{seed}.png", frames)
    summary = {"weights": str(video_stage_weights(run, train_cfg, cfg.stage)), "episode": source.label,
               "prompt": prompt, "seeds": seeds, "videos": outputs,
               "reranker": None if ranking is None else str(cfg.reranker.name),
               "scores": None if ranking is None else [float(s) for s in ranking.scores],
               "details": None if ranking is None else ranking.details,
               "chosen": 0 if ranking is None else ranking.best}
    write_json(run_dir / "generate.json", summary)
    chosen = f"; {cfg.reranker.name} keeps seed {seeds[summary['chosen']]}" if ranking is not None else ""
    print(f"wrote {len(outputs)} videos to {run_dir}{chosen}")
    return summary
