"""`tiny_dit`: a small pixel-space diffusion transformer for CPU work and tests.

3D patch embedding, adaLN-Zero conditioning on per-frame time and pooled text, cross-attention to
the text tokens, and first-frame conditioning: the clean first frame comes in with t = 1 (as in
Wan2.2 TI2V) and, with `concat_first_frame`, is also stacked on the channels of every frame, so
each patch sees the observation at its own place (the inductive bias a model this small needs).

With `prediction="x"` (the default) the network outputs the clean video and `velocity` returns
v = (x_hat - x_t) / (1 - t), so the loss is still vidar's velocity loss: a transformer over large
pixel patches predicts data far more easily than it reproduces the noise that v = x_1 - x_0
contains (Li & He, "Back to Basics: Let Denoising Generative Models Denoise", 2025).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vidar.backbones.base import Backbone, TextCondition
from vidar.backbones.text import HashTextEncoder
from vidar.errors import ConfigError


def sincos_1d(positions: Tensor, dim: int) -> Tensor:
    """Sine-cosine features [N, dim] of positions [N]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=positions.device) / half)
    angles = positions.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1)


def sincos_3d(frames: int, height: int, width: int, dim: int, device: torch.device) -> Tensor:
    """Fixed 3D position features [frames * height * width, dim] for any grid size."""
    axis = (dim // 3) // 2 * 2
    t, h, w = torch.meshgrid(
        torch.arange(frames, device=device), torch.arange(height, device=device), torch.arange(width, device=device),
        indexing="ij",
    )
    features = [sincos_1d(g.reshape(-1), axis) for g in (t, h, w)]
    out = torch.cat(features, dim=1)
    return F.pad(out, (0, dim - out.shape[1]))


def timestep_features(t: Tensor, dim: int) -> Tensor:
    """Sine-cosine features of times in [0, 1] (scaled to [0, 1000] for resolution)."""
    return sincos_1d(t.reshape(-1) * 1000.0, dim).reshape(*t.shape, dim)


class Attention(nn.Module):
    """Multi-head attention with scaled_dot_product_attention; self-attention when no context is given."""

    def __init__(self, dim: int, heads: int, context_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, context_mask: Tensor | None = None) -> Tensor:
        b, n, d = x.shape
        context = x if context is None else context
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        mask = None if context_mask is None else context_mask[:, None, None, :]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class DiTBlock(nn.Module):
    """Self-attention, cross-attention to text, MLP; adaLN-Zero modulation per token."""

    def __init__(self, dim: int, heads: int, text_dim: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)
        self.cross = Attention(dim, heads, context_dim=text_dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: Tensor, cond: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(F.silu(cond)).chunk(6, dim=-1)
        x = x + gate1 * self.attn(self.norm1(x) * (1 + scale1) + shift1)
        x = x + self.cross(self.norm_cross(x), text, text_mask)
        return x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)


class TinyDiT(Backbone):
    """A small DiT over pixels: identity latent codec, hashed-word text encoder, per-frame times."""

    _no_split_modules = ["DiTBlock"]  # what trainer=fsdp wraps (and checkpoints) one by one

    def __init__(
        self,
        channels: int = 3,
        dim: int = 128,
        depth: int = 4,
        heads: int = 4,
        patch_size: tuple[int, int, int] | list[int] = (1, 8, 8),
        text_dim: int = 64,
        text_layers: int = 2,
        mlp_ratio: float = 4.0,
        concat_first_frame: bool = True,
        prediction: str = "x",
        min_noise: float = 0.05,
    ):
        super().__init__()
        if dim % heads:
            raise ConfigError(f"backbone.params.dim={dim} must be divisible by backbone.params.heads={heads}")
        if prediction not in ("x", "v"):
            raise ConfigError(f"backbone.params.prediction must be 'x' or 'v', got {prediction!r}")
        self.channels, self.dim, self.concat_first_frame = channels, dim, concat_first_frame
        self.prediction, self.min_noise = prediction, float(min_noise)
        self.patch_size = tuple(int(p) for p in patch_size)
        if len(self.patch_size) != 3:
            raise ConfigError(f"backbone.params.patch_size must have 3 entries (t, h, w), got {patch_size}")
        in_channels = 2 * channels if concat_first_frame else channels
        self.patch_embed = nn.Conv3d(in_channels, dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.text_encoder = HashTextEncoder(dim=text_dim, layers=text_layers)
        self.time_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.text_pool = nn.Linear(text_dim, dim)
        self.blocks = nn.ModuleList(DiTBlock(dim, heads, text_dim, mlp_ratio) for _ in range(depth))
        self.final_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(dim, 2 * dim)
        self.final = nn.Linear(dim, math.prod(self.patch_size) * channels)
        for layer in (self.final_modulation, self.final):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    # --- latent codec: identity in pixel space ---------------------------------------------------

    def encode(self, video: Tensor) -> Tensor:
        return video.permute(0, 2, 1, 3, 4).contiguous()

    def decode(self, latents: Tensor) -> Tensor:
        return latents.permute(0, 2, 1, 3, 4).contiguous()

    # --- text conditioner ------------------------------------------------------------------------

    def encode_text(self, prompts: list[str]) -> TextCondition:
        tokens, mask = self.text_encoder(list(prompts))
        return TextCondition(tokens, mask)

    # --- velocity network ------------------------------------------------------------------------

    def velocity(self, x_t: Tensor, t: Tensor, text: TextCondition) -> Tensor:
        b, c, frames, height, width = x_t.shape
        pt, ph, pw = self.patch_size
        if frames % pt or height % ph or width % pw:
            raise ConfigError(
                f"latent grid {frames}x{height}x{width} is not divisible by patch_size {self.patch_size}; "
                "change data.num_frames / data.height / data.width or backbone.params.patch_size"
            )
        gt, gh, gw = frames // pt, height // ph, width // pw
        inputs = x_t
        if self.concat_first_frame:  # frame 0 is the clean observation (the module keeps it so)
            inputs = torch.cat([x_t, x_t[:, :, :1].expand_as(x_t)], dim=1)
        tokens = self.patch_embed(inputs).flatten(2).transpose(1, 2)
        tokens = tokens + sincos_3d(gt, gh, gw, self.dim, x_t.device).to(tokens.dtype)[None]

        # a token's time is the noisiest of its frames; clean conditioning frames keep t = 1
        token_time = t.reshape(b, gt, pt).amin(dim=2)
        time_emb = self.time_mlp(timestep_features(token_time, self.dim).to(tokens.dtype))  # [B, gt, D]
        mask = text.mask
        pooled = (text.tokens * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1)
        cond = time_emb + self.text_pool(pooled)[:, None]
        cond = cond.repeat_interleave(gh * gw, dim=1)  # [B, N, D], frame-major like the tokens

        for block in self.blocks:
            tokens = block(tokens, cond, text.tokens, mask)
        shift, scale = self.final_modulation(F.silu(cond)).chunk(2, dim=-1)
        out = self.final(self.final_norm(tokens) * (1 + scale) + shift)  # [B, N, pt*ph*pw*C]
        out = out.view(b, gt, gh, gw, pt, ph, pw, c)
        out = out.permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(b, c, frames, height, width)
        if self.prediction == "v":
            return out
        remaining = (1 - t).clamp_min(self.min_noise)[:, None, :, None, None].to(out.dtype)
        return (out - x_t) / remaining
