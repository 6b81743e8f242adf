"""The shared LightningModule for video models: rectified-flow training and sampling over any backbone."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor

from vidar.atomic import write_json
from vidar.backbones.base import Backbone, TextCondition
from vidar.errors import ConfigError
from vidar.training.checks import require_finite_loss
from vidar.training.distributed import clip_gradients, sharded
from vidar.training.schedules import SCHEDULES, adamw_with_warmup, budget_spent
from vidar.video import flow
from vidar.video.cache import EncodingCache
from vidar.video.pipeline import VideoPipeline
from vidar.video.io import to_uint8_frames, write_mp4, write_strip
from vidar.video.metrics import imagined_frame_error
from vidar.video.state import NO_CLIP_STATES, StateEncoder

log = logging.getLogger(__name__)


class VideoDiffusionModule(L.LightningModule):
    """Trains G with the rectified-flow loss; first-frame conditioning, text dropout and CFG sampling.

    With a `state_encoder` (`video.state_conditioning`), G also sees the joint state at the first frame: one
    token beside the prompt's (vidar.video.state), trained with the backbone and saved with its weights.

    Defaults are the paper's Wan2.2 values: AdamW (0.9, 0.999), eps 1e-8, lr 2e-5, warm-up 200,
    weight decay 0.1; sampling with shift 5, classifier-free guidance 5.
    """

    def __init__(
        self,
        backbone: Backbone,
        lr: float = 2e-5,
        warmup_steps: int = 200,
        weight_decay: float = 0.1,
        lr_decay: str = "constant",
        lr_cooldown: float = 0.2,
        betas: Sequence[float] = (0.9, 0.999),
        eps: float = 1e-8,
        timestep_sampler: flow.TimestepKind = "logit_normal",
        timestep_shift: float = 1.0,
        logit_mean: float = 0.0,
        logit_std: float = 1.0,
        text_dropout: float = 0.1,
        guidance_scale: float = 5.0,
        sample_steps: int = 20,
        sample_shift: float = 5.0,
        sampler: str = "euler",
        fps: float = 8.0,
        val_samples: int = 1,
        sample_dir: str | None = None,
        encoding_cache: EncodingCache | None = None,
        state_encoder: StateEncoder | None = None,
    ):
        super().__init__()
        flow.sampler(sampler)  # an unknown name fails here, not at the first validation
        if lr_decay not in SCHEDULES:
            raise ConfigError(f"unknown lr_decay {lr_decay!r}; choose one of {', '.join(SCHEDULES)}")
        self.save_hyperparameters(ignore=["backbone", "encoding_cache", "state_encoder"])
        self.backbone = backbone
        self.encoding_cache = encoding_cache
        self.state_encoder = state_encoder

    # --- conditioning --------------------------------------------------------------------------

    def frame_times(self, t: Tensor, latent_frames: int) -> Tensor:
        """Per-frame times [B, T']: t for generated frames, 1 (clean) for the conditioning frames."""
        return flow.conditioned_times(t, latent_frames, self.backbone.condition_latent_frames)

    def generated_mask(self, latents: Tensor) -> Tensor:
        """True on latent frames that are generated (and so in the loss), False on conditioning frames."""
        mask = torch.ones(latents.shape[2], dtype=torch.bool, device=latents.device)
        mask[: self.backbone.condition_latent_frames] = False
        return mask[None, None, :, None, None]

    def drop_text(self, prompts: Sequence[str]) -> list[str]:
        """Replace each prompt by the empty prompt with probability `text_dropout` (for CFG)."""
        keep = torch.rand(len(prompts)) >= self.hparams.text_dropout
        return [p if k else "" for p, k in zip(prompts, keep.tolist())]

    # --- training ------------------------------------------------------------------------------

    def encode_video(self, video: Tensor, clip_keys: Sequence[str] | None = None) -> Tensor:
        """Latents of clips [B, T, 3, H, W]; read from the encoding cache when there is one and the clips have keys."""
        if self.encoding_cache is None or clip_keys is None:
            return self.backbone.encode(video)
        return self.encoding_cache.latents(self.backbone, video, clip_keys, agree=self._agree())

    def encode_text(self, prompts: Sequence[str]) -> TextCondition:
        """Text conditioning of prompts, through the encoding cache when there is one."""
        if self.encoding_cache is None:
            return self.backbone.encode_text(list(prompts))
        return self.encoding_cache.text(self.backbone, list(prompts), agree=self._agree())

    def condition(self, prompts: Sequence[str], states: Tensor | None = None) -> TextCondition:
        """The text condition of prompts, with the state token of each when G conditions on the joint state."""
        text = self.encode_text(prompts)
        if self.state_encoder is None:
            return text
        if states is None:
            raise ConfigError("this video model conditions on the robot's joint state (video.state_conditioning); "
                              "its clips must carry qpos")
        return self.state_encoder.append(text, states)

    def first_states(self, batch: dict[str, Any]) -> Tensor | None:
        """The joint state at each clip's first frame [B, state_dim], when G conditions on it."""
        if self.state_encoder is None:
            return None
        if "qpos" not in batch:
            raise ConfigError(NO_CLIP_STATES.format(clips="this batch's clips"))
        return batch["qpos"][:, 0]

    def _agree(self):
        """Under sharded training, how ranks agree on the number of encoder calls (every rank joins each one)."""
        if self._trainer is None or not sharded(self.trainer):
            return None
        return lambda calls: int(self.all_gather(torch.tensor(calls, device=self.device)).max())

    def flow_loss(self, video: Tensor, prompts: Sequence[str], t: Tensor | None = None,
                  noise: Tensor | None = None, clip_keys: Sequence[str] | None = None,
                  generator: torch.Generator | None = None, states: Tensor | None = None) -> Tensor:
        """Rectified-flow loss of one batch; conditioning frames are neither noised nor in the loss.

        Without `noise`, it is drawn from `generator` (a CPU generator, for a repeatable loss) or the global RNG.
        `states`: the joint state at each clip's first frame, for a model that conditions on it.
        """
        latents = self.encode_video(video, clip_keys)
        text = self.condition(prompts, states)
        if noise is None and generator is not None:
            noise = torch.randn(latents.shape, generator=generator).to(latents)
        elif noise is None:
            noise = torch.randn_like(latents)
        if t is None:
            hp = self.hparams
            t = flow.sample_timesteps(latents.shape[0], hp.timestep_sampler, hp.timestep_shift,
                                      hp.logit_mean, hp.logit_std, device=latents.device)
        times = self.frame_times(t, latents.shape[2])
        x_t = flow.interpolate(noise, latents, times)
        velocity = self.backbone.velocity(x_t, times, text)
        return flow.flow_loss(velocity, noise, latents, self.generated_mask(latents))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        loss = self.flow_loss(batch["video"], self.drop_text(batch["prompt"]), clip_keys=batch.get("clip_key"),
                              states=self.first_states(batch))
        require_finite_loss(loss, self.global_step, "video")
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["video"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        video = batch["video"]
        generator = torch.Generator().manual_seed(batch_idx)
        b = video.shape[0]
        t = ((torch.arange(b) + 0.5) / b).to(video.device)  # fixed times: a comparable number each epoch
        loss = self.flow_loss(video, batch["prompt"], t=t, clip_keys=batch.get("clip_key"), generator=generator,
                              states=self.first_states(batch))
        self.log("val/loss", loss, prog_bar=True, batch_size=b)
        if batch_idx == 0 and self.hparams.val_samples > 0 and (self.trainer.is_global_zero or sharded(self.trainer)):
            self.write_samples(batch)  # sharded weights: every rank joins the sampling's forward passes

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        clip_gradients(self, optimizer, gradient_clip_val, gradient_clip_algorithm)

    def configure_optimizers(self):
        hp = self.hparams
        total = self.trainer.max_steps if self._trainer is not None and self.trainer.max_steps > 0 else None
        if hp.lr_decay == "cosine" and total is None:
            raise ConfigError("lr_decay=cosine decays to 0 at the stage's last step: set the stage's max_steps")
        parameters = list(self.backbone.trainable_parameters())
        if self.state_encoder is not None:
            parameters += list(self.state_encoder.parameters())
        spent = (lambda: budget_spent(self.trainer)) if hp.lr_decay == "cooldown" else None
        return adamw_with_warmup(parameters, hp.lr, hp.warmup_steps, hp.weight_decay, betas=tuple(hp.betas),
                                 eps=hp.eps, decay=hp.lr_decay, total_steps=total, spent=spent,
                                 cooldown=hp.lr_cooldown)

    # --- sampling ------------------------------------------------------------------------------

    def pipeline(self, steps: int | None = None, guidance_scale: float | None = None, shift: float | None = None,
                 sampler: str | None = None, max_batch: int | None = None, precision: str = "auto",
                 eta: float = 0.0) -> VideoPipeline:
        """The sampling pipeline over this module's backbone; unset settings are the module's sampling hparams
        (`eta` > 0: stochastic Euler sampling, `flow.stochastic_step`)."""
        hp = self.hparams
        return VideoPipeline(
            self.backbone, steps=hp.sample_steps if steps is None else steps,
            guidance_scale=hp.guidance_scale if guidance_scale is None else guidance_scale,
            shift=hp.sample_shift if shift is None else shift, sampler=sampler or hp.sampler,
            max_batch=max_batch, precision=precision, encode_text=self.encode_text, encode_state=self.state_encoder,
            eta=eta,
        )

    @torch.no_grad()
    def generate(self, first_frames: Tensor, prompts: Sequence[str], num_frames: int, seeds: Sequence[int] = (0,),
                 steps: int | None = None, guidance_scale: float | None = None, shift: float | None = None,
                 states: Tensor | None = None) -> Tensor:
        """Imagine videos [B, K, num_frames, 3, H, W] from first frames [B, 3, H, W] (and, for a model that
        conditions on it, the joint states [B, state_dim] there) with this module's pipeline."""
        return self.pipeline(steps, guidance_scale, shift)(first_frames, prompts, num_frames, seeds, states=states)

    def write_samples(self, batch: dict[str, Any]) -> list[Path]:
        """Imagine the first `val_samples` clips of a batch; save mp4 (real | imagined), a PNG strip, and the
        imagined frames' per-frame L1 / PSNR against the real ones (logged as val/imagined_l1, val/imagined_psnr).

        Under a sharded strategy every rank calls this with its own batch (the same number of clips on each,
        so the ranks run the same forward passes); rank 0 writes its samples.
        """
        n = min(self.hparams.val_samples, batch["video"].shape[0])
        if sharded(self.trainer):
            n = int(self.all_gather(torch.tensor(n, device=self.device)).min())
        real = batch["video"][:n]
        was_training = self.training
        self.eval()
        states = self.first_states(batch)
        imagined = self.generate(real[:, 0], batch["prompt"][:n], num_frames=real.shape[1], seeds=[0],
                                 states=None if states is None else states[:n])[:, 0]
        self.train(was_training)
        error = imagined_frame_error(real, imagined.to(real))  # against the expert's real future frames
        self.log("val/imagined_l1", sum(error["l1"]) / len(error["l1"]), batch_size=n)
        self.log("val/imagined_psnr", sum(error["psnr"]) / len(error["psnr"]), batch_size=n)
        if not self.trainer.is_global_zero:
            return []
        folder = Path(self.hparams.sample_dir or Path(self.trainer.default_root_dir) / "samples")
        written = []
        for i in range(n):
            frames = to_uint8_frames(torch.cat([real[i], imagined[i]], dim=-1))  # side by side
            stem = folder / f"step{self.global_step:06d}_{i}"
            written.append(write_mp4(stem.with_suffix(".mp4"), frames, self.hparams.fps))
            written.append(write_strip(stem.with_suffix(".png"), frames))
        write_json(folder / f"step{self.global_step:06d}_error.json", {"step": self.global_step, "clips": n, **error})
        log.info("wrote %d validation samples to %s (imagined frames: L1 %.4f, PSNR %.2f dB)", n, folder,
                 sum(error["l1"]) / len(error["l1"]), sum(error["psnr"]) / len(error["psnr"]))
        return written
