"""`hunyuan`: HunyuanVideo-I2V over diffusers' own `HunyuanVideoTransformer3DModel` and `AutoencoderKLHunyuanVideo`.

Image-to-video by token replacement (`image_condition_type="token_replace"`, HunyuanVideo-I2V's
16-channel variant): the clean VAE latent of the first observation fills the first latent frame;
the transformer modulates that frame's tokens with timestep 0 by itself, and takes one timestep per
sample for the other frames. The shared module keeps the first frame clean (t = 1) and out of the
loss. Latents are scaled by the VAE config's `scaling_factor` (0.476986) only, as diffusers'
HunyuanVideo pipelines do.

Text, as diffusers' HunyuanVideo pipelines encode it: the LLaVA-Llama-3 text encoder's language model
reads the prompt inside diffusers' HunyuanVideo prompt template; its hidden states two layers below
the last, cropped to the prompt (`crop_start`), are the token embeddings, and CLIP-L (text encoder 2)
gives the pooled projection. vidar's `encode_text` sees prompts only, so unlike diffusers' I2V
pipeline no image tokens enter the LLaVA prompt (the template is the text-only one); the image
conditions the model through the replaced first-frame tokens. The pooled CLIP vector travels as
`TextCondition.pooled`.

The distilled I2V transformer embeds a guidance value (`guidance_embeds`); it gets the fixed
`embedded_guidance` (x 1000, as diffusers' pipeline passes it) in training and sampling alike.

Presets (`backbone.preset`):
- `i2v_13b`: the real model, from `backbone.pretrained`: the hub id hunyuanvideo-community/HunyuanVideo-I2V
  (fetched into the Hugging Face cache on first use) or a local diffusers-format copy with the
  subfolders transformer/, vae/, text_encoder/, text_encoder_2/, tokenizer/ and tokenizer_2/, loaded offline.
- `tiny`: the same classes with random weights and tiny widths, for CPU work and tests; both
  tokenizers are byte-pair tokenizers trained in memory (Llama-3 and CLIP special tokens), no file.

The VAE and both text encoders are frozen (no gradients, eval mode, out of `trainable_parameters`);
only the transformer trains.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from diffusers import AutoencoderKLHunyuanVideo, HunyuanVideoTransformer3DModel
from diffusers.pipelines.hunyuan_video.pipeline_hunyuan_video import DEFAULT_PROMPT_TEMPLATE
from torch import Tensor
from transformers import (
    AutoTokenizer,
    CLIPTextConfig,
    CLIPTextModel,
    CLIPVisionConfig,
    LlamaConfig,
    LlavaConfig,
    LlavaForConditionalGeneration,
    PreTrainedTokenizerBase,
    PreTrainedTokenizerFast,
)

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

PRESETS = ("i2v_13b", "tiny")
PROMPT_TEMPLATE = DEFAULT_PROMPT_TEMPLATE["template"]  # diffusers' text-only HunyuanVideo template
HIDDEN_LAYERS_TO_SKIP = 2  # diffusers' num_hidden_layers_to_skip: hidden_states[-3]
CLIP_TOKENS = 77  # diffusers' CLIP max_sequence_length
MAX_TEXT_TOKENS = {"i2v_13b": 256, "tiny": 128}  # 256: diffusers' HunyuanVideo pipelines' max_sequence_length
EMBEDDED_GUIDANCE = 6.0  # diffusers' HunyuanVideo-I2V (token_replace) example: guidance_scale=6.0

#: HunyuanVideo-I2V's transformer, diffusers' "HYVideo-T/2-I2V-16ch" (3072 = 24 heads x 128, 20 + 40 blocks)
I2V_13B_TRANSFORMER = {
    "in_channels": 16, "out_channels": 16, "num_attention_heads": 24, "attention_head_dim": 128, "num_layers": 20,
    "num_single_layers": 40, "num_refiner_layers": 2, "mlp_ratio": 4.0, "patch_size": 2, "patch_size_t": 1,
    "qk_norm": "rms_norm", "guidance_embeds": True, "text_embed_dim": 4096, "pooled_projection_dim": 768,
    "rope_theta": 256.0, "rope_axes_dim": (16, 56, 56), "image_condition_type": "token_replace",
}
TINY_TRANSFORMER = {**I2V_13B_TRANSFORMER, "num_attention_heads": 2, "attention_head_dim": 12, "num_layers": 1,
                    "num_single_layers": 1, "num_refiner_layers": 1, "mlp_ratio": 2.0, "text_embed_dim": 16,
                    "pooled_projection_dim": 8, "rope_axes_dim": (4, 4, 4)}
#: diffusers' AutoencoderKLHunyuanVideo defaults are the real VAE (16 channels, 8x space, 4x time); tiny widths
TINY_VAE = {"block_out_channels": (8, 8, 8, 8), "layers_per_block": 1, "norm_num_groups": 4}
TINY_LLAMA = {"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 3, "num_attention_heads": 2,
              "num_key_value_heads": 2, "max_position_embeddings": 512}
TINY_VISION = {"hidden_size": 8, "intermediate_size": 16, "num_hidden_layers": 2, "num_attention_heads": 2,
               "image_size": 28, "patch_size": 14}
TINY_CLIP = {"hidden_size": 8, "intermediate_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2,
             "projection_dim": 8, "max_position_embeddings": CLIP_TOKENS}
LLAMA_SPECIAL = ["<|end_of_text|>", "<|begin_of_text|>", "<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>",
                 "<unk>"]
CLIP_SPECIAL = ["<|endoftext|>", "<|startoftext|>"]

Parts = tuple[HunyuanVideoTransformer3DModel, AutoencoderKLHunyuanVideo, LlavaForConditionalGeneration,
              CLIPTextModel, PreTrainedTokenizerBase, PreTrainedTokenizerBase]


def tiny_llama_tokenizer() -> PreTrainedTokenizerFast:
    """A Llama-3-style tokenizer (pad 0, bos 1, header and eot tokens unsplit) for the prompt template."""
    corpus = [PROMPT_TEMPLATE.format(""), *PROMPT_CORPUS]
    return tiny_tokenizer(corpus, LLAMA_SPECIAL, "<|begin_of_text|> $A", 512, pad_token="<|end_of_text|>",
                          bos_token="<|begin_of_text|>", eos_token="<|eot_id|>", unk_token="<unk>")


def tiny_clip_tokenizer() -> PreTrainedTokenizerFast:
    """A CLIP-style tokenizer: <|startoftext|> prompt <|endoftext|>, padded with <|endoftext|> (id 0)."""
    return tiny_tokenizer(PROMPT_CORPUS, CLIP_SPECIAL, "<|startoftext|> $A <|endoftext|>", 256,
                          bos_token="<|startoftext|>", eos_token="<|endoftext|>", pad_token="<|endoftext|>",
                          unk_token="<|endoftext|>")


def tiny_components() -> Parts:
    """The tiny preset: diffusers' and transformers' own classes, random init, HunyuanVideo-I2V layout."""
    tokenizer, tokenizer_2 = tiny_llama_tokenizer(), tiny_clip_tokenizer()
    llama = LlamaConfig(vocab_size=len(tokenizer), pad_token_id=0, bos_token_id=1, eos_token_id=4, **TINY_LLAMA)
    text_encoder = LlavaForConditionalGeneration(LlavaConfig(
        text_config=llama, vision_config=CLIPVisionConfig(**TINY_VISION), image_token_index=len(tokenizer)))
    text_encoder_2 = CLIPTextModel(CLIPTextConfig(vocab_size=len(tokenizer_2), pad_token_id=0, bos_token_id=1,
                                                  eos_token_id=0, **TINY_CLIP))
    return (HunyuanVideoTransformer3DModel(**TINY_TRANSFORMER), AutoencoderKLHunyuanVideo(**TINY_VAE),
            text_encoder, text_encoder_2, tokenizer, tokenizer_2)


def layout_help(folder: Any) -> str:
    """What `preset=i2v_13b` expects on disk, and how to pick the tiny preset instead."""
    return (
        f"backbone.pretrained={folder} must be the hub id hunyuanvideo-community/HunyuanVideo-I2V (the "
        "token_replace variant) or a local diffusers-format copy of it holding transformer/ "
        "(HunyuanVideoTransformer3DModel), vae/ (AutoencoderKLHunyuanVideo), text_encoder/ "
        "(LlavaForConditionalGeneration), text_encoder_2/ (CLIPTextModel), tokenizer/ and tokenizer_2/. "
        "For a small random-init model on CPU use backbone.preset=tiny"
    )


def pretrained_components(folder: str | Path | None, dtype: torch.dtype) -> Parts:
    """Load the six parts of a local diffusers-format folder, offline; a missing part is a ConfigError."""
    loaders = {
        "transformer": lambda path: load_diffusers_model(HunyuanVideoTransformer3DModel, path, torch.float32),
        # kept in float32, like wan22's VAE
        "vae": lambda path: AutoencoderKLHunyuanVideo.from_pretrained(path, torch_dtype=torch.float32,
                                                                      local_files_only=True),
        "text_encoder": lambda path: LlavaForConditionalGeneration.from_pretrained(path, dtype=dtype,
                                                                                   local_files_only=True),
        "text_encoder_2": lambda path: CLIPTextModel.from_pretrained(path, dtype=dtype, local_files_only=True),
        "tokenizer": lambda path: AutoTokenizer.from_pretrained(path, local_files_only=True),
        "tokenizer_2": lambda path: AutoTokenizer.from_pretrained(path, local_files_only=True),
    }
    return load_local_parts(folder, loaders, "backbone=hunyuan preset=i2v_13b", layout_help)


class HunyuanBackbone(DiffusersBackbone):
    """HunyuanVideo-I2V in vidar's convention: 16-channel scaled VAE latents, first latent frame token-replaced."""

    name, presets, frozen_parts = "hunyuan", PRESETS, ("vae", "text_encoder", "text_encoder_2")
    parts = ("transformer", "vae", "text_encoder", "text_encoder_2", "tokenizer", "tokenizer_2")
    layout_help = staticmethod(layout_help)
    tokenizer_parts = ("tokenizer", "tokenizer_2")

    def __init__(
        self,
        preset: str = "i2v_13b",
        pretrained: str | None = None,
        gradient_checkpointing: bool = False,
        max_text_tokens: int | None = None,
        dtype: str = "float32",
        embedded_guidance: float = EMBEDDED_GUIDANCE,
    ):
        super().__init__()
        weights_dtype = self.weights_dtype(preset, dtype)
        parts = tiny_components() if preset == "tiny" else pretrained_components(pretrained, weights_dtype)
        self.transformer, self.vae, self.text_encoder, self.text_encoder_2, self.tokenizer, self.tokenizer_2 = parts
        self._check_parts(pretrained)
        self.preset = preset
        self.max_text_tokens = int(max_text_tokens or MAX_TEXT_TOKENS[preset])
        self.embedded_guidance = float(embedded_guidance)
        self.scaling_factor = float(self.vae.config.scaling_factor)
        self.temporal_stride = int(self.vae.temporal_compression_ratio)
        self.spatial_stride = int(self.vae.spatial_compression_ratio)
        # the prompt starts after the template's prefix (diffusers' crop_start, 95 for the Llama-3 tokenizer)
        self.tokenizer.padding_side = "right"
        self.crop_start = len(self.tokenizer(PROMPT_TEMPLATE.split("{}")[0]).input_ids)
        if preset == "i2v_13b" and self.crop_start != DEFAULT_PROMPT_TEMPLATE["crop_start"]:
            log.warning("the tokenizer puts the prompt at token %d, diffusers' template says %d", self.crop_start,
                        DEFAULT_PROMPT_TEMPLATE["crop_start"])
        self.freeze(gradient_checkpointing, weights_dtype)
        log.info("hunyuan preset=%s: %.1fM trainable transformer parameters, %d-channel latents", preset,
                 sum(p.numel() for p in self.transformer.parameters()) / 1e6, self.vae.config.latent_channels)

    def _check_parts(self, pretrained: str | None) -> None:
        config = self.transformer.config
        if config.image_condition_type != "token_replace":
            raise ConfigError(
                f"the transformer's image_condition_type is {config.image_condition_type!r}, backbone=hunyuan needs "
                "'token_replace' (HunyuanVideo-I2V, not its 33-channel latent_concat variant); "
                f"{layout_help(pretrained)}"
            )
        pairs = [("VAE latent_channels", self.vae.config.latent_channels, "in_channels", config.in_channels),
                 ("text encoder width", self.text_encoder.config.text_config.hidden_size, "text_embed_dim",
                  config.text_embed_dim),
                 ("text encoder 2 width", self.text_encoder_2.config.hidden_size, "pooled_projection_dim",
                  config.pooled_projection_dim)]
        for what, value, key, expected in pairs:
            if value != expected:
                raise ConfigError(f"the {what} {value} does not match the transformer's {key} {expected}; "
                                  f"{layout_help(pretrained)}")

    # --- shapes --------------------------------------------------------------------------------

    def size_multiple(self) -> tuple[int, int]:
        """Height and width multiples the VAE and the transformer's patches need (16 x 16)."""
        stride = self.spatial_stride * self.transformer.config.patch_size
        return stride, stride

    # --- latent codec --------------------------------------------------------------------------

    @torch.no_grad()
    def encode(self, video: Tensor) -> Tensor:
        """Pixels [B, T, 3, H, W] in [-1, 1] -> scaled latents [B, 16, (T-1)//4+1, H/8, W/8].

        Clips of other sizes are padded to 4k+1 frames and multiples of 16 first (`pad_to_grid`).
        """
        video = pad_to_grid(video, self.temporal_stride, self.size_multiple(), self.name)
        pixels = video.permute(0, 2, 1, 3, 4).to(self.vae.dtype)
        latents = self.vae.encode(pixels).latent_dist.mode()
        return (latents.float() * self.scaling_factor).to(video.dtype)

    @torch.no_grad()
    def decode(self, latents: Tensor) -> Tensor:
        """Scaled latents [B, 16, T', h, w] -> pixels [B, 4(T'-1)+1, 3, 8h, 8w] in [-1, 1]."""
        raw = latents.float() / self.scaling_factor
        pixels = self.vae.decode(raw.to(self.vae.dtype)).sample
        return pixels.permute(0, 2, 1, 3, 4).to(latents.dtype).contiguous()

    # --- text conditioner ----------------------------------------------------------------------

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> TextCondition:
        """Llama hidden states of the templated prompt (cropped, zero past its end) + the CLIP pooled vector."""
        cleaned = [" ".join(p.split()) for p in prompts]
        device = self.transformer.device
        inputs = self.tokenizer([PROMPT_TEMPLATE.format(p) for p in cleaned], padding="max_length",
                                max_length=self.crop_start + self.max_text_tokens, truncation=True,
                                return_attention_mask=True, return_tensors="pt")
        ids, mask = inputs.input_ids.to(device), inputs.attention_mask.to(device)
        states = self.text_encoder.get_decoder()(input_ids=ids, attention_mask=mask, output_hidden_states=True)
        hidden = states.hidden_states[-(HIDDEN_LAYERS_TO_SKIP + 1)][:, self.crop_start:]
        mask = mask[:, self.crop_start:].bool()
        clip = self.tokenizer_2(cleaned, padding="max_length", max_length=CLIP_TOKENS, truncation=True,
                                return_tensors="pt")
        pooled = self.text_encoder_2(clip.input_ids.to(device)).pooler_output
        return TextCondition((hidden * mask[..., None]).float(), mask, pooled.float())

    # --- velocity network ----------------------------------------------------------------------

    def diffusers_timestep(self, t: Tensor) -> Tensor:
        """Per-latent-frame times [B, T'] -> diffusers' per-sample timestep [B] ((1 - t) x 1000).

        The first frame must be the clean condition (t = 1; the transformer gives its tokens timestep 0
        itself) and the other frames must share one time: HunyuanVideo takes one timestep per sample.
        """
        n, noisy = self.condition_latent_frames, t[:, -1]
        if (t[:, :n] != 1).any() or (t[:, n:] != noisy[:, None]).any():
            raise ValueError("backbone=hunyuan needs t = 1 on the first latent frame and one time on all others, "
                             f"got {t.tolist()}")
        return to_diffusers_timestep(noisy)

    def transformer_output(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        """The raw diffusers prediction (noise - data) for our x_t and per-frame times t."""
        dtype = self.transformer.dtype
        timestep = self.diffusers_timestep(t).float()  # float32: bf16 steps are 4 apart near 1000
        if text.pooled is None:
            raise ValueError("backbone=hunyuan needs the pooled CLIP vector of its own encode_text (TextCondition.pooled)")
        guidance = None
        if self.transformer.config.guidance_embeds:  # diffusers passes the guidance scale x 1000
            guidance = torch.full_like(timestep, self.embedded_guidance * 1000.0)
        context = (text.tokens * text.mask[..., None]).to(dtype)
        return self.transformer(x_t.to(dtype), timestep, context, text.mask.to(dtype),
                                text.pooled.to(dtype), guidance, return_dict=False)[0]

    def velocity(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        """v = x_1 - x_0 from HunyuanVideo's noise - data prediction; t is [B, T'], 1 on the clean first frame."""
        return from_diffusers_velocity(self.transformer_output(x_t, t, text)).to(x_t.dtype)
