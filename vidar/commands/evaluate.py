"""`python -m vidar eval policy=scripted task=transfer_cube episodes=N`: success rates in the simulator."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from vidar.errors import VidarError

log = logging.getLogger(__name__)


class EvaluationError(VidarError):
    """Some episodes of an evaluation raised; the finished ones are kept."""


def evaluate(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Roll `cfg.policy` out on seeds cfg.seed, cfg.seed+1, ...; results.json and videos go into `run_dir`."""
    from vidar.policies import build_policy
    from vidar.sim.evaluate import check_task_split, evaluate_policy

    check_task_split(cfg.task, cfg.split)  # before a policy loads any weights
    policy = build_policy(cfg.policy)
    results = evaluate_policy(
        policy, cfg.task, split=cfg.split, episodes=cfg.episodes, seed=cfg.seed, out_dir=run_dir,
        camera_height=cfg.camera_height, camera_width=cfg.camera_width, max_steps=cfg.max_steps,
        video_episodes=cfg.video_episodes,
        video_stride=cfg.video_stride, video_view=cfg.video_view,
        instruction=cfg.get("instruction"), stop_on_success=cfg.stop_on_success,
        progress=cfg.progress, policy_name=str(cfg.policy.get("name", "policy")),
    )
    stages = ", ".join(f"{k}: {v:.2f}" for k, v in results["stage_rates"].items())
    kept = f", {results['resumed_episodes']} kept from an earlier run" if results["resumed_episodes"] else ""
    print(f"{results['policy']} on {cfg.task}/{cfg.split}: success rate {results['success_rate']:.2f} over "
          f"{results['episodes']} episodes (reward stages {stages}{kept}); results in {run_dir / 'results.json'}")
    if results["fallbacks"]:
        print(f"{results['fallbacks']} rankings were decided by the reranker's fallback (the reasons are in "
              "results.json's per-episode details); reranker.params.on_error=raise makes them errors")
    if results["errors"]:
        seeds = ", ".join(str(e["seed"]) for e in results["errors"])
        raise EvaluationError(f"{len(results['errors'])} of {cfg.episodes} episodes failed (seeds {seeds}; first: "
                              f"{results['errors'][0]['error']}); the {results['episodes']} that finished are in "
                              f"{run_dir / 'results.json'}: fix the cause and rerun the same command (hydra.run.dir="
                              f"{run_dir}) to run only the missing ones")
    return results
