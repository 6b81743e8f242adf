"""`wan22`: Wan2.2 TI2V-5B over diffusers' own `WanTransformer3DModel` and `AutoencoderKLWan`, with UMT5 text.

Image-to-video as in Wan2.2 TI2V: the clean VAE latent of the first observation fills the first
latent frame and its tokens get diffusers timestep 0 (per-token timesteps, `expand_timesteps`);
the shared module keeps that frame clean (t = 1) and out of the loss. Latents are normalised with
the VAE config's `latents_mean` / `latents_std` exactly as diffusers' Wan pipelines do.

Presets (`backbone.preset`):
- `ti2v_5b`: the real model, from `backbone.pretrained`: the hub id Wan-AI/Wan2.2-TI2V-5B-Diffusers
  (fetched into the Hugging Face cache on first use) or a local diffusers-format copy with the
  subfolders transformer/, vae/, text_encoder/ and tokenizer/, loaded offline.
- `tiny`: the same classes with random weights and tiny widths, for CPU work and tests. Its
  tokenizer is a byte-pair tokenizer trained in memory (with the `tokenizers` library) on vidar's
  prompt template over the printable ASCII alphabet, so any ASCII prompt tokenizes with no file.

The VAE and the text encoder are frozen (no gradients, eval mode, out of `trainable_parameters`);
only the transformer trains.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from diffusers import AutoencoderKLWan, WanTransformer3DModel
from torch import Tensor
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

from vidar.backbones.base import TextCondition
from vidar.backbones.diffusers_common import (
    PROMPT_CORPUS,
    DiffusersBackbone,
    load_diffusers_model,
    load_local_parts,
    pad_to_grid,
    tiny_tokenizer,
)
from vidar.errors import ConfigError
from vidar.backbones.diffusers_time import from_diffusers_velocity, to_diffusers_timestep

log = logging.getLogger(__name__)

PRESETS = ("ti2v_5b", "tiny")
LATENT_CHANNELS = 48

#: Wan2.2 TI2V-5B's VAE layout (Wan-AI/Wan2.2-TI2V-5B-Diffusers vae/config.json), minus its statistics
TI2V_5B_VAE = {
    "base_dim": 160, "decoder_base_dim": 256, "z_dim": LATENT_CHANNELS, "dim_mult": [1, 2, 4, 4],
    "num_res_blocks": 2, "temperal_downsample": [False, True, True], "is_residual": True,
    "in_channels": 12, "out_channels": 12, "patch_size": 2, "scale_factor_spatial": 16, "scale_factor_temporal": 4,
}
#: Wan2.2 TI2V-5B's transformer (dim 3072 = 24 heads x 128, 30 layers, patches 1x2x2, UMT5-XXL text)
TI2V_5B_TRANSFORMER = {
    "patch_size": (1, 2, 2), "num_attention_heads": 24, "attention_head_dim": 128, "in_channels": LATENT_CHANNELS,
    "out_channels": LATENT_CHANNELS, "text_dim": 4096, "freq_dim": 256, "ffn_dim": 14336, "num_layers": 30,
}

TINY_VAE = {**TI2V_5B_VAE, "base_dim": 8, "decoder_base_dim": 8, "dim_mult": [1, 1, 1, 1], "num_res_blocks": 1,
            "latents_mean": [0.0] * LATENT_CHANNELS, "latents_std": [1.0] * LATENT_CHANNELS}
TINY_TRANSFORMER = {**TI2V_5B_TRANSFORMER, "num_attention_heads": 2, "attention_head_dim": 12, "text_dim": 16,
                    "freq_dim": 32, "ffn_dim": 32, "num_layers": 2, "rope_max_seq_len": 64}
TINY_TEXT = {"d_model": 16, "d_kv": 8, "d_ff": 32, "num_layers": 1, "num_heads": 2,
             "relative_attention_num_buckets": 8, "relative_attention_max_distance": 32}
MAX_TEXT_TOKENS = {"ti2v_5b": 512, "tiny": 64}  # 512: diffusers' Wan2.2 pipelines' max_sequence_length


def t5_tiny_tokenizer(vocab_size: int = 256) -> PreTrainedTokenizerFast:
    """A T5-style tokenizer (pad 0, eos 1, unk 2) trained in memory; keeps the end of long prompts."""
    return tiny_tokenizer(PROMPT_CORPUS, ["<pad>", "</s>", "<unk>"], "$A </s>", vocab_size,
                          pad_token="<pad>", eos_token="</s>", unk_token="<unk>", truncation_side="left")


def tiny_components() -> tuple[WanTransformer3DModel, AutoencoderKLWan, UMT5EncoderModel, PreTrainedTokenizerBase]:
    """The tiny preset: diffusers' and transformers' own classes, random init, TI2V-5B layout."""
    tokenizer = t5_tiny_tokenizer()
    text_encoder = UMT5EncoderModel(UMT5Config(vocab_size=len(tokenizer), pad_token_id=0, eos_token_id=1, **TINY_TEXT))
    return WanTransformer3DModel(**TINY_TRANSFORMER), AutoencoderKLWan(**TINY_VAE), text_encoder, tokenizer


def layout_help(folder: Any) -> str:
    """What `preset=ti2v_5b` expects on disk, and how to pick the tiny preset instead."""
    return (
        f"backbone.pretrained={folder} must be the hub id Wan-AI/Wan2.2-TI2V-5B-Diffusers or a local "
        "diffusers-format copy of it holding transformer/ (WanTransformer3DModel), vae/ (AutoencoderKLWan), "
        "text_encoder/ (UMT5EncoderModel) and tokenizer/. "
        "For a small random-init model on CPU use backbone.preset=tiny"
    )


def pretrained_components(
    folder: str | Path | None, dtype: torch.dtype
) -> tuple[WanTransformer3DModel, AutoencoderKLWan, UMT5EncoderModel, PreTrainedTokenizerBase]:
    """Load the four parts of a local diffusers-format folder, offline; a missing part is a ConfigError."""
    loaders = {
        "transformer": lambda path: load_diffusers_model(WanTransformer3DModel, path, torch.float32),  # master weights
        # diffusers' pipelines keep the Wan VAE in float32
        "vae": lambda path: AutoencoderKLWan.from_pretrained(path, torch_dtype=torch.float32, local_files_only=True),
        "text_encoder": lambda path: UMT5EncoderModel.from_pretrained(path, dtype=dtype, local_files_only=True),
        "tokenizer": lambda path: AutoTokenizer.from_pretrained(path, local_files_only=True),
    }
    return load_local_parts(folder, loaders, "backbone=wan22 preset=ti2v_5b", layout_help)


class Wan22Backbone(DiffusersBackbone):
    """Wan2.2 TI2V in vidar's convention: 48-channel VAE latents, first latent frame clean at timestep 0."""

    name, presets, frozen_parts = "wan22", PRESETS, ("vae", "text_encoder")
    parts = ("transformer", "vae", "text_encoder", "tokenizer")
    layout_help = staticmethod(layout_help)

    def __init__(
        self,
        preset: str = "ti2v_5b",
        pretrained: str | None = None,
        gradient_checkpointing: bool = False,
        max_text_tokens: int | None = None,
        dtype: str = "float32",
    ):
        super().__init__()
        weights_dtype = self.weights_dtype(preset, dtype)
        parts = tiny_components() if preset == "tiny" else pretrained_components(pretrained, weights_dtype)
        self.transformer, self.vae, self.text_encoder, self.tokenizer = parts
        if self.vae.config.z_dim != LATENT_CHANNELS:
            raise ConfigError(
                f"the VAE has {self.vae.config.z_dim} latent channels, Wan2.2 TI2V-5B has {LATENT_CHANNELS} "
                f"(a Wan2.1 folder?); {layout_help(pretrained)}"
            )
        if self.vae.config.z_dim != self.transformer.config.in_channels:
            raise ConfigError(
                f"the VAE's z_dim {self.vae.config.z_dim} does not match the transformer's in_channels "
                f"{self.transformer.config.in_channels}; {layout_help(pretrained)}"
            )
        self.preset = preset
        self.max_text_tokens = int(max_text_tokens or MAX_TEXT_TOKENS[preset])
        self.temporal_stride = int(self.vae.config.scale_factor_temporal)
        self.spatial_stride = int(self.vae.config.scale_factor_spatial)
        self.freeze(gradient_checkpointing, weights_dtype)
        channels = self.vae.config.z_dim
        self.register_buffer("latents_mean", torch.tensor(self.vae.config.latents_mean).view(1, channels, 1, 1, 1),
                             persistent=False)
        self.register_buffer("latents_std", torch.tensor(self.vae.config.latents_std).view(1, channels, 1, 1, 1),
                             persistent=False)
        log.info("wan22 preset=%s: %.1fM trainable transformer parameters, %d-channel latents", preset,
                 sum(p.numel() for p in self.transformer.parameters()) / 1e6, channels)

    # --- shapes --------------------------------------------------------------------------------

    def size_multiple(self) -> tuple[int, int]:
        """Height and width multiples the VAE and the transformer's patches need (32 x 32 for TI2V-5B)."""
        _, ph, pw = self.transformer.config.patch_size
        return self.spatial_stride * ph, self.spatial_stride * pw

    # --- latent codec --------------------------------------------------------------------------

    @torch.no_grad()
    def encode(self, video: Tensor) -> Tensor:
        """Pixels [B, T, 3, H, W] in [-1, 1] -> normalised latents [B, 48, (T-1)//4+1, H/16, W/16].

        Clips of other sizes are padded to 4k+1 frames and multiples of 32 first (`pad_to_grid`).
        """
        video = pad_to_grid(video, self.temporal_stride, self.size_multiple(), self.name)
        pixels = video.permute(0, 2, 1, 3, 4).to(self.vae.dtype)
        latents = self.vae.encode(pixels).latent_dist.mode()
        return ((latents.float() - self.latents_mean) / self.latents_std).to(video.dtype)

    @torch.no_grad()
    def decode(self, latents: Tensor) -> Tensor:
        """Normalised latents [B, 48, T', h, w] -> pixels [B, 4(T'-1)+1, 3, 16h, 16w] in [-1, 1]."""
        raw = latents.float() * self.latents_std + self.latents_mean
        pixels = self.vae.decode(raw.to(self.vae.dtype)).sample
        return pixels.permute(0, 2, 1, 3, 4).to(latents.dtype).contiguous()

    # --- text conditioner ----------------------------------------------------------------------

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> TextCondition:
        """UMT5 token embeddings padded to `max_text_tokens`, zero past each prompt's end (as diffusers does)."""
        cleaned = [" ".join(p.split()) for p in prompts]
        inputs = self.tokenizer(cleaned, padding="max_length", max_length=self.max_text_tokens, truncation=True,
                                add_special_tokens=True, return_attention_mask=True, return_tensors="pt")
        device = self.latents_mean.device
        ids, mask = inputs.input_ids.to(device), inputs.attention_mask.to(device)
        hidden = self.text_encoder(ids, mask).last_hidden_state
        mask = mask.bool()
        return TextCondition((hidden * mask[..., None]).float(), mask)

    # --- velocity network ----------------------------------------------------------------------

    def diffusers_timesteps(self, t: Tensor, latent_shape: torch.Size) -> Tensor:
        """Per-latent-frame times [B, T'] -> diffusers' per-token timesteps [B, N] ((1 - t) x 1000)."""
        b, _, frames, height, width = latent_shape
        pt, ph, pw = self.transformer.config.patch_size
        if frames % pt or height % ph or width % pw:
            raise ConfigError(f"latent grid {frames}x{height}x{width} is not divisible by the Wan patch "
                              f"{pt}x{ph}x{pw}; change data.num_frames / data.height / data.width")
        token_time = t.reshape(b, frames // pt, pt).amin(dim=2)  # a token is as noisy as its noisiest frame
        return to_diffusers_timestep(token_time).repeat_interleave((height // ph) * (width // pw), dim=1)

    def transformer_output(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        """The raw diffusers prediction (noise - data) for our x_t and per-frame times t."""
        dtype = self.transformer.dtype
        timestep = self.diffusers_timesteps(t, x_t.shape).float()  # float32: bf16 steps are 4 apart near 1000
        context = (text.tokens * text.mask[..., None]).to(dtype)
        return self.transformer(x_t.to(dtype), timestep, context, return_dict=False)[0]

    def velocity(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        """v = x_1 - x_0 from Wan's noise - data prediction; t is [B, T'], 1 on the clean first frame."""
        return from_diffusers_velocity(self.transformer_output(x_t, t, text)).to(x_t.dtype)
