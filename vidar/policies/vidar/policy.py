"""The Vidar policy itself: plan K imagined futures in one batched call, keep the reranker's pick, execute
its decoded actions (see the package docstring for the two modes)."""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from vidar.data.clips import clip_frame_times
from vidar.data.observation import layout, build_prompt, unified_frame
from vidar.embodiment import EmbodimentSpec, get_embodiment
from vidar.errors import ConfigError
from vidar.policies.base import attempt, unwrap
from vidar.policies.frames import (FrameDecoder, module_device, smooth_over_frames, smoothing_window, steps_of,
                                   to_control_rate)
from vidar.policies.vidar.settings import MODES
from vidar.protocol import EpisodeContext, Observation
from vidar.rerank.base import Candidates, Reranker, checked_ranking
from vidar.video.io import to_uint8_frames

if TYPE_CHECKING:
    from vidar.video.pipeline import VideoPipeline

log = logging.getLogger(__name__)


@dataclass
class Plan:
    """One planning round: the chosen video and its actions at 50 Hz, and what it cost."""

    videos: torch.Tensor       # [K, T, 3, H, W] in [-1, 1]
    chosen: int
    scores: list[float]
    details: list[dict[str, float]]
    actions: np.ndarray        # [steps, 14] at 50 Hz from the observation on
    timing: dict[str, float]   # generation / rerank / decode / total seconds


class VidarPolicy:
    """pi = I o G: plan K imagined futures, keep the reranker's pick, execute its decoded actions."""

    def __init__(
        self,
        pipeline: VideoPipeline,
        decoder: FrameDecoder,
        reranker: Reranker | None,
        height: int,
        width: int,
        num_frames: int,
        fps: float,
        candidates: int = 4,
        mode: str = "receding_horizon",
        replan_every: int | None = None,
        seed: int = 0,
        embodiment: str | EmbodimentSpec = "aloha",
        smooth_frames: int = 1,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(f"policy.mode must be one of {', '.join(MODES)}, got {mode!r}")
        if int(num_frames) < 2:
            raise ConfigError(f"policy.num_frames must be at least 2 (the observation and one future frame), "
                              f"got {num_frames}")
        if int(candidates) < 1:
            raise ConfigError(f"policy.candidates (K) must be a positive integer, got {candidates}")
        self.pipeline, self.decoder, self.reranker = pipeline, decoder, reranker
        self.spec = self.embodiment = get_embodiment(embodiment)
        self.height, self.width = int(height), int(width)
        layout(self.spec, self.height, self.width)
        self.num_frames, self.fps = int(num_frames), float(fps)
        limit = None if reranker is None else reranker.max_candidates
        self.candidates = min(int(candidates), limit) if limit else int(candidates)
        if reranker is None:
            self.candidates = 1
        self.mode = mode
        half = max(1, (self.num_frames - 1) // 2)
        execute = self.num_frames - 1 if mode == "open_loop" else int(replan_every or half)
        if not 1 <= execute <= self.num_frames - 1:
            raise ConfigError(f"policy.replan_every must be between 1 and num_frames - 1 = {self.num_frames - 1} "
                              f"frames, got {replan_every}")
        self.execute_frames = execute
        self.execute_steps = steps_of(execute, self.fps, self.spec.control_hz)
        self.seed = int(seed)
        self.smooth_frames = smoothing_window(smooth_frames)  # an even or non-positive window fails at build
        self.history = True  # keep every plan, imagined frame and the first candidates (eval's videos, info)
        self.reset(EpisodeContext("", 0))

    # --- the policy protocol -------------------------------------------------------------------

    def reset(self, context: EpisodeContext) -> None:
        """A new episode: seeds derive from the scene seed, so an episode's candidates are reproducible."""
        self.context = context
        self.planned = 0
        self.chunks: list[dict[str, Any]] = []
        self._imagined: list[np.ndarray] = []
        self._first_candidates: np.ndarray | None = None

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """Plan from this observation and return the steps to execute before the next plan."""
        return unwrap(self.act_batch([self], [observation], [instruction])[0])

    @classmethod
    def act_batch(cls, policies: Sequence[VidarPolicy], observations: Sequence[Observation],
                  instructions: Sequence[str]) -> list[np.ndarray | Exception]:
        """act() for several episode streams (served robots) at once: their K candidates in one sampling call.

        Each entry is the chunk or the exception of that stream alone (see `policies.base.act_batch`)."""
        plans = cls.plan_batch(policies, [o.images for o in observations], instructions,
                               [o.qpos for o in observations])
        return [plan if isinstance(plan, Exception) else attempt(policy.record, plan)
                for policy, plan in zip(policies, plans)]

    def record(self, plan: Plan) -> np.ndarray:
        """Keep what `plan` decided (episode info, imagined frames) and return the steps to execute."""
        chunk = plan.actions[: self.execute_steps]
        entry = {"chunk": self.planned, "chosen": plan.chosen, "scores": plan.scores, "details": plan.details,
                 "steps": len(chunk), **{f"{k}_s": round(v, 4) for k, v in plan.timing.items()}}
        self.planned += 1
        if not self.history:  # a served copy: only the last plan, so a connection open for days stays small
            self.chunks = [entry]
            return chunk
        self.chunks.append(entry)
        frames = to_uint8_frames(plan.videos[plan.chosen])
        step_frames = np.minimum(np.round(np.arange(len(chunk)) * self.fps / self.spec.control_hz).astype(int), len(frames) - 1)
        self._imagined.extend(frames[step_frames])
        if entry["chunk"] == 0:
            self._first_candidates = np.stack([to_uint8_frames(video) for video in plan.videos])
        return chunk

    def fork(self) -> VidarPolicy:
        """Another episode stream over the same models (one per robot `vidar serve` answers), keeping no history."""
        clone = copy.copy(self)
        own = getattr(self.reranker, "fork", None)  # a reranker with per-stream state (vlm's call log) forks too
        clone.reranker = own() if callable(own) else self.reranker
        clone.history = False
        clone.reset(EpisodeContext("", 0))
        return clone

    @property
    def chunk_steps(self) -> int:
        """Simulator (50 Hz) steps executed from each plan."""
        return self.execute_steps

    @property
    def camera_size(self) -> tuple[int, int]:
        """The top camera's size inside the unified frame: larger camera frames are resized down to it."""
        y0, y1, x0, x1 = layout(self.spec, self.height, self.width)[self.spec.cameras[0].name]
        return y1 - y0, x1 - x0

    def chunk_info(self) -> dict[str, Any]:
        """The last plan: chosen candidate, its score, every candidate's score, timings (seconds)."""
        if not self.chunks:
            return {}
        last = self.chunks[-1]
        return {"chosen": last["chosen"], "score": last["scores"][last["chosen"]], "scores": last["scores"],
                "timing": {k[:-2]: v for k, v in last.items() if k.endswith("_s")}}

    def imagined_frames(self) -> np.ndarray:
        """The chosen imagined frame of every executed step (uint8 [steps, H, W, 3])."""
        if not self._imagined:
            return np.zeros((0, self.height, self.width, 3), dtype=np.uint8)
        return np.stack(self._imagined)

    def episode_info(self) -> dict[str, Any]:
        """Per chunk: the chosen candidate, every candidate's score and its terms, and the planning times;
        `fallbacks`: the rankings the reranker's fallback decided (a detail carrying `fallback`: its reason)."""
        return {"candidates": self.candidates, "mode": self.mode, "execute_frames": self.execute_frames,
                "fallbacks": sum(any("fallback" in d for d in c["details"]) for c in self.chunks),
                "chunks": self.chunks}

    def extra_videos(self) -> dict[str, tuple[np.ndarray, float]]:
        """The first chunk's K candidates side by side, at the clip rate."""
        if self._first_candidates is None:
            return {}
        k, t, h, w, c = self._first_candidates.shape
        tiled = self._first_candidates.transpose(1, 2, 0, 3, 4).reshape(t, h, k * w, c)
        return {"candidates": (tiled, self.fps)}

    # --- planning ------------------------------------------------------------------------------

    def observe(self, images: dict[str, np.ndarray]) -> torch.Tensor:
        """Camera images {name: uint8 [H, W, 3]} -> the unified frame [3, height, width] in [-1, 1]."""
        return unified_frame(images, self.spec, self.height, self.width)

    def plan(self, images: dict[str, np.ndarray], instruction: str, qpos: np.ndarray | None = None) -> Plan:
        """K candidates from the unified frame of `images` (and the joint state `qpos`, for a video model that
        conditions on it), the reranker's pick, its actions at 50 Hz."""
        return unwrap(self.plan_batch([self], [images], [instruction], [qpos])[0])

    def state_of(self, qpos: np.ndarray | None) -> torch.Tensor:
        """The joint state G conditions on, float32 [state_dim]; an error without one."""
        if qpos is None:
            raise ConfigError("this Vidar policy's video model conditions on the joint state "
                              "(video.state_conditioning); give the observation's qpos")
        state = torch.as_tensor(np.asarray(qpos, dtype=np.float32)).flatten()
        if state.numel() != self.spec.state_dim:
            raise ConfigError(f"the observation's qpos has {state.numel()} entries; {self.spec.name} has "
                              f"{self.spec.state_dim}")
        return state

    def seeds(self) -> list[int]:
        """The K seeds of the next plan: from the scene seed and the chunk index, so episodes reproduce."""
        return [self.seed + 1000 * self.context.seed + self.candidates * self.planned + k
                for k in range(self.candidates)]

    @staticmethod
    @torch.no_grad()
    def plan_batch(policies: Sequence[VidarPolicy], images: Sequence[dict[str, np.ndarray]],
                   instructions: Sequence[str], states: Sequence[np.ndarray | None] | None = None,
                   ) -> list[Plan | Exception]:
        """One plan per policy; policies sharing a pipeline, horizon and K sample in one batched call. `states`:
        each stream's joint state (qpos), which a video model trained with state conditioning needs.

        A stream whose frame cannot be built or whose candidates cannot be ranked gets its exception and the
        others their plans; a failed sampling call is the exception of every stream in it (sampled once)."""
        groups: dict[tuple, list[int]] = {}
        for i, policy in enumerate(policies):
            groups.setdefault((id(policy.pipeline), policy.num_frames, policy.candidates), []).append(i)
        plans: list[Plan | Exception | None] = [None] * len(policies)
        for rows in groups.values():
            frames: dict[int, torch.Tensor] = {}
            joints: dict[int, torch.Tensor] = {}
            uses_state = getattr(policies[rows[0]].pipeline, "uses_state", False)  # a stand-in G may not say
            for i in rows:
                frame = attempt(policies[i].observe, images[i])
                if uses_state and not isinstance(frame, Exception):
                    joint = attempt(policies[i].state_of, None if states is None else states[i])
                    if isinstance(joint, Exception):
                        frame = joint
                    else:
                        joints[i] = joint
                if isinstance(frame, Exception):
                    plans[i] = frame
                else:
                    frames[i] = frame
            rows = list(frames)
            if not rows:
                continue
            lead = policies[rows[0]]
            observations = torch.stack([frames[i] for i in rows])
            device = module_device(lead.pipeline.backbone)
            conditions = {"states": torch.stack([joints[i] for i in rows]).to(device)} if uses_state else {}
            start = time.perf_counter()
            try:
                videos = lead.pipeline(observations.to(device),
                                       [build_prompt(policies[i].spec, instructions[i]) for i in rows],
                                       lead.num_frames, [policies[i].seeds() for i in rows],
                                       **conditions).float().cpu()
            except Exception as error:  # noqa: BLE001 - no single stream caused it: each one's entry
                for i in rows:
                    plans[i] = error
                continue
            generation = time.perf_counter() - start
            for j, i in enumerate(rows):
                plans[i] = attempt(policies[i].choose, videos[j], observations[j], instructions[i], generation)
        return plans

    def choose(self, videos: torch.Tensor, observation: torch.Tensor, instruction: str, generation: float) -> Plan:
        """The reranker's pick among K videos [K, T, 3, H, W] and its actions at 50 Hz."""
        start = time.perf_counter()
        candidates = Candidates(videos, observation, instruction, self.fps, self.spec, decode=self.decoder)
        if self.candidates > 1 and self.reranker is not None:
            ranking = checked_ranking(self.reranker, candidates)
            chosen, scores, details = ranking.best, [round(float(s), 6) for s in ranking.scores], ranking.details
        else:
            chosen, scores, details = 0, [0.0], [{}]
        reranked = time.perf_counter()
        actions = candidates.actions()[chosen] if candidates.decoded else self.decoder(videos[chosen])
        actions = smooth_over_frames(actions.numpy(), self.smooth_frames)
        plan = to_control_rate(actions, clip_frame_times(self.num_frames, self.fps), self.spec.control_hz)
        done = time.perf_counter()
        timing = {"generation": generation, "rerank": reranked - start, "decode": done - reranked,
                  "total": generation + done - start}
        return Plan(videos, chosen, scores, details, plan, timing)
