"""`python -m vidar generate run=RUN`: K imagined videos from an episode's first observation, reranked."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from vidar.atomic import write_json
from vidar.data.embodiment import get_embodiment
from vidar.data.hdf5 import list_episodes, read_episode
from vidar.data.observation import aggregate, build_prompt
from vidar.data.sources import target_source
from vidar.policies.frames import FrameDecoder
from vidar.policies.vidar import build_reranker
from vidar.rerank.base import Candidates
from vidar.runs import has_idm, load_idm, load_video, video_stage_weights
from vidar.video.io import to_uint8_frames, write_mp4, write_strip

log = logging.getLogger(__name__)


def generate(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Write K candidate videos (mp4 + PNG strip), their scores and the chosen index into `run_dir`."""
    run = Path(cfg.run).expanduser()
    module, train_cfg = load_video(run, cfg.stage, cfg.get("device", "auto"), pretrained=cfg.get("pretrained"))
    d = train_cfg.data
    episode_path = Path(cfg.episode) if cfg.episode else list_episodes(target_source(d)["root"])[0]
    episode = read_episode(episode_path, instruction=cfg.instruction or d.get("instruction"))
    spec = get_embodiment(episode.embodiment)
    first = aggregate({name: view[:1] for name, view in episode.views.items()}, spec, d.height, d.width)
    first = torch.from_numpy(first).permute(0, 3, 1, 2).float() / 127.5 - 1
    instruction = cfg.instruction or episode.instruction
    prompt = build_prompt(spec, instruction)
    seeds = [cfg.seed + k for k in range(cfg.samples)]
    pipeline = module.pipeline(steps=cfg.steps, guidance_scale=cfg.guidance_scale, shift=cfg.shift,
                               sampler=cfg.get("sampler"), max_batch=cfg.get("max_batch"))
    device = next(module.parameters()).device
    videos = pipeline(first.to(device), [prompt], num_frames=cfg.num_frames or d.num_frames, seeds=seeds)[0].cpu()

    ranking, reranker = None, build_reranker(cfg.get("reranker"))
    if reranker is not None and len(seeds) > 1:
        idm_run = cfg.get("idm_run") or run
        decoder = FrameDecoder(load_idm(idm_run, device)[0]) if has_idm(idm_run) else None
        ranking = reranker.rank(Candidates(videos, first[0], instruction, d.fps, spec, decode=decoder))
    outputs = []
    for seed, video in zip(seeds, videos):
        frames = to_uint8_frames(video)
        outputs.append(str(write_mp4(run_dir / f"sample_seed{seed}.mp4", frames, d.fps)))
        write_strip(run_dir / f"sample_seed{seed}.png", frames)
    summary = {"weights": str(video_stage_weights(run, train_cfg, cfg.stage)), "episode": str(episode_path),
               "prompt": prompt, "seeds": seeds, "videos": outputs,
               "reranker": None if ranking is None else str(cfg.reranker.name),
               "scores": None if ranking is None else [float(s) for s in ranking.scores],
               "details": None if ranking is None else ranking.details,
               "chosen": 0 if ranking is None else ranking.best}
    write_json(run_dir / "generate.json", summary)
    chosen = f"; {cfg.reranker.name} keeps seed {seeds[summary['chosen']]}" if ranking is not None else ""
    print(f"wrote {len(outputs)} videos to {run_dir}{chosen}")
    return summary
