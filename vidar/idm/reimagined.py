"""Training the IDM on the video model's own rendering of the demonstrations: their clips re-imagined by G.

The policy's IDM reads imagined frames. Training it on frames round-tripped through the video model's codec
(`vidar.idm.codec_round_trip`) doubled the policy's success on the `experiment=cpu_policy` run, but the codec
is only part of what separates an imagined frame from a rendered one: the video model's own errors (a
smeared cube, a blurred gripper) come on top. Here each demonstration is cut into clips at the video model's
frame rate and length; each clip's latents are noised part of the way (`strength`, diffusers' img2img
convention: the last `round(strength * steps)` of the sampler's steps are run) and denoised by a trained video
model from its real first frame and prompt (`VideoPipeline.reimagine`). A small strength keeps the clip's
motion, so the real actions still label its frames, and gives the frames G's rendering; strength 1 would be
a new imagined future that the real actions no longer describe.

The clips are re-imagined once, before the first training step (`ReimaginedFrames.prepare`, in the main
process; one uint8 copy of the frames in memory). Each training item then takes its frame's re-imagined
version with probability `probability`; a frame no clip re-imagines (the first frame of each series, which a
clip only conditions on) stays rendered, and the count is logged. With `codec_round_trip.precompute=true`
too, the re-imagined frames replace their share first and the codec round trip applies to the rest.

Config (`idm.train.reimagined`): `run` (a run folder with a trained video model, e.g. a finished
`experiment=cpu_policy` run), `probability` (0 turns it off), `strength`, `steps` / `sampler` /
`guidance_scale` / `shift` (null: the run's `video.*` sampling settings), `batch_size` (clips per sampling
call), `seed`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from vidar.data.augment import WrappedDataset, plain_dataset
from vidar.data.observation import to_model_range
from vidar.errors import ConfigError, DataError
from vidar.idm.codec_round_trip import with_stored_frame
from vidar.video.io import to_uint8

log = logging.getLogger(__name__)

KEYS = ("run", "probability", "strength", "steps", "sampler", "guidance_scale", "shift", "batch_size", "seed")


def enabled(config: Mapping[str, Any] | None) -> bool:
    """Whether `idm.train.reimagined` turns re-imagining on (a probability above 0)."""
    return bool(config) and float(config.get("probability") or 0) > 0


def check_config(config: Mapping[str, Any] | None) -> None:
    """Raise ConfigError for unknown keys, a probability or strength out of range, or no video run named (the
    run folder itself is checked where runs are read: `vidar.stages.idm.require_video_run`)."""
    unknown = sorted(set(config or {}) - set(KEYS))
    if unknown:
        raise ConfigError(f"idm.train.reimagined has unknown keys {unknown}; allowed: {', '.join(KEYS)}")
    if not enabled(config):
        return
    probability, strength = float(config["probability"]), float(config.get("strength") or 0)
    if not 0 < probability <= 1:
        raise ConfigError(f"idm.train.reimagined.probability={probability} must be in (0, 1]; 0 turns it off")
    if not 0 < strength <= 1:
        raise ConfigError(f"idm.train.reimagined.strength={strength} must be in (0, 1], e.g. 0.5: the share of "
                          "the sampler's steps run from the partly noised clip")
    if not config.get("run"):
        raise ConfigError("idm.train.reimagined needs `run`, a run folder with a trained video model (e.g. a "
                          "finished experiment=cpu_policy run); or set idm.train.reimagined.probability=0")


class Reimagining:
    """A trained video model (`pipeline`) and how it re-imagines clips of `num_frames` frames at `fps`."""

    def __init__(self, pipeline, num_frames: int, fps: float, height: int, width: int, probability: float,
                 strength: float, batch_size: int = 8, seed: int = 0) -> None:
        if num_frames < 2:
            raise ConfigError(f"re-imagining needs clips of at least 2 frames (the first conditions), got {num_frames}")
        self.pipeline, self.num_frames, self.fps = pipeline, int(num_frames), float(fps)
        self.height, self.width = int(height), int(width)
        self.probability, self.strength = float(probability), float(strength)
        self.batch_size, self.seed = max(1, int(batch_size)), int(seed)

    @classmethod
    def from_run(cls, config: Mapping[str, Any], module, cfg) -> Reimagining:
        """The re-imagining `idm.train.reimagined` (`config`) asks for, with the video run's loaded module and
        config (`vidar.stages.idm.load_reimagining` loads them)."""
        pipeline = module.pipeline(steps=config.get("steps"), guidance_scale=config.get("guidance_scale"),
                                   shift=config.get("shift"), sampler=config.get("sampler"))
        return cls(pipeline, int(cfg.data.num_frames), float(cfg.data.fps), int(cfg.data.height),
                   int(cfg.data.width), float(config["probability"]), float(config["strength"]),
                   int(config.get("batch_size") or 8), int(config.get("seed") or 0))

    def wrap(self, dataset: Dataset) -> ReimaginedFrames:
        """`dataset` (a FrameDataset, possibly wrapped) whose items take their re-imagined frames; `prepare()`
        computes them."""
        return ReimaginedFrames(dataset, self)

    def frame_step(self, stored_fps: float, label: str) -> int:
        """Stored frames between two of the video model's frames; the rates must divide."""
        ratio = float(stored_fps) / self.fps
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise DataError(f"{label}: stored at {stored_fps:g} fps, which is not a whole multiple of the video "
                            f"model's {self.fps:g} fps; re-imagining needs the video model's frames to fall on "
                            "stored ones (train it with a data.fps that divides the stored rate)")
        return int(round(ratio))

    def clip_starts(self, steps: int, step: int) -> list[int]:
        """Starts of the clips that cover every stored frame of an episode of `steps` frames except each
        series' first: one series of back-to-back clips per offset in [0, step), the last one ending on the
        series' last frame."""
        span = step * (self.num_frames - 1)
        starts = []
        for offset in range(step):
            last = offset + ((steps - 1 - offset) // step) * step  # the series' last stored frame
            if last - offset < span:
                continue  # shorter than one clip: left rendered
            series = list(range(offset, last - span + 1, span))
            if series[-1] + span < last:
                series.append(last - span)
            starts.extend(series)
        return starts

    @torch.no_grad()
    def reimagine(self, clips: Tensor, prompts: list[str], seeds: list[int], states: Tensor | None) -> Tensor:
        """Clips [B, T, 3, H, W] in [-1, 1] -> their re-imagined frames, the same shape."""
        conditions = {"states": states} if states is not None and self.pipeline.uses_state else {}
        return self.pipeline.reimagine(clips, prompts, self.strength, seeds, **conditions)


class ReimaginedFrames(WrappedDataset):
    """A frame dataset whose items take, with probability `reimagining.probability`, their frame as the video
    model re-imagines it (computed once for every training frame by `prepare()`, kept as uint8)."""

    def __init__(self, dataset: Dataset, reimagining: Reimagining) -> None:
        super().__init__(dataset)
        self.reimagining = reimagining
        self.probability = reimagining.probability
        self.frames: Tensor | None = None
        self.available: Tensor | None = None

    def prepare(self) -> None:
        """Re-imagine every episode's clips and keep each training item's frame (once)."""
        if self.frames is not None:
            return
        plain, r = plain_dataset(self.dataset), self.reimagining
        store = plain.store
        if (store.height, store.width) != (r.height, r.width):
            raise ConfigError(f"the IDM trains on {store.height}x{store.width} frames but the video model of "
                              f"idm.train.reimagined.run makes {r.height}x{r.width}; use a run trained at the IDM's "
                              "data.height / data.width")
        row_of = {key: row for row, key in enumerate(plain.items)}
        frames = torch.zeros(len(plain.items), 3, store.height, store.width, dtype=torch.uint8)
        available = torch.zeros(len(plain.items), dtype=torch.bool)
        jobs = []  # (episode, stored indices of one clip)
        for episode, meta in enumerate(store.meta):
            if meta.get("instruction") is None:
                raise DataError(f"{store.episodes[episode].label}: stores no instruction, which the video model's "
                                "prompt needs; re-imagining reads each episode's own")
            step = r.frame_step(meta["fps"], store.episodes[episode].label)
            for start in r.clip_starts(int(meta["num_steps"]), step):
                indices = start + step * np.arange(r.num_frames)
                if any((episode, int(t)) in row_of for t in indices[1:]):
                    jobs.append((episode, indices))
        begin = time.perf_counter()
        for first in range(0, len(jobs), r.batch_size):
            batch = jobs[first:first + r.batch_size]
            loaded = [store.load(episode, indices) for episode, indices in batch]
            clips = torch.stack([to_model_range(clip) for clip, _, _, _ in loaded])
            states = None
            if all(qpos is not None for _, _, qpos, _ in loaded):
                states = torch.stack([torch.from_numpy(np.ascontiguousarray(qpos[0])) for _, _, qpos, _ in loaded])
            seeds = [r.seed + first + i for i in range(len(batch))]
            out = to_uint8(r.reimagine(clips, [prompt for _, _, _, prompt in loaded], seeds, states))
            for (episode, indices), video in zip(batch, out):
                for j in range(1, len(indices)):
                    row = row_of.get((episode, int(indices[j])))
                    if row is not None:
                        frames[row], available[row] = video[j], True
        self.frames, self.available = frames, available
        log.info("re-imagined %d of %d training frames with %s (%d clips, strength %g) in %.1f s; %d stay rendered "
                 "(a series' first frame, which a clip only conditions on)", int(available.sum()), len(available),
                 type(r.pipeline.backbone).__name__, len(jobs), r.strength, time.perf_counter() - begin,
                 int((~available).sum()))

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self.frames is None:
            raise RuntimeError("ReimaginedFrames: prepare() re-imagines the clips and must run before an item is "
                               "read (FrameDataModule.train_dataloader() runs it; vidar.data.augment.prepare_dataset "
                               "does it for a stack of wrappers)")
        item = self.dataset[index]
        if self.available[index] and torch.rand(()) < self.probability:
            return with_stored_frame(item, self.frames[index])
        return item
