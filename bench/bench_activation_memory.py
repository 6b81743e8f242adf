"""Activation memory of Wan2.2 TI2V-5B's transformer per training sample, measured on CPU by extrapolation.

The blocks have the real width (3072 = 24 heads x 128, FFN 14336, UMT5-XXL's 4096-wide text); only the
number of video tokens is cut (the full 61 x 640 x 736 clip has 7,360) and the depth is 1 or 2 blocks.
Every tensor autograd saves for the backward pass is counted once (by storage) under bf16 autocast, as
trainer.precision=bf16-mixed runs it; the difference between 2 blocks and 1 is one block's share. Three
token counts separate a constant part (autocast's bf16 copies of the block's weights, saved for the
backward matmuls) from the part linear in tokens (a least-squares line; the largest relative misfit is
printed: attention through SDPA's fused kernels keeps no tokens x tokens scores, so nothing grows
faster), which is extrapolated to 7,360 video tokens and 30 blocks. With activation checkpointing only each block's
input is kept, plus one block's activations while it is recomputed.

Run: python bench/bench_activation_memory.py [--tokens 368 736 1472]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from diffusers import WanTransformer3DModel

from vidar.backbones.wan22 import TI2V_5B_TRANSFORMER

FULL_VIDEO_TOKENS, TEXT_TOKENS, LAYERS, DIM = 7360, 512, 30, 3072


def saved_bytes(layers: int, video_tokens: int) -> int:
    """Bytes autograd saves in one forward of a `layers`-block model on `video_tokens` tokens (batch 1)."""
    torch.manual_seed(0)
    model = WanTransformer3DModel(**{**TI2V_5B_TRANSFORMER, "num_layers": layers}).train()
    frames, rows = 16, 2  # latent grid 16 x (2 x 2) x (cols x 2): tokens = 16 * 2 * cols
    cols = video_tokens // (frames * rows)
    x = torch.randn(1, 48, frames, rows * 2, cols * 2)
    timestep = torch.full((1, frames * rows * cols), 500.0)
    text = torch.randn(1, TEXT_TOKENS, 4096)
    seen: dict[int, int] = {}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        seen[storage.data_ptr()] = storage.nbytes()
        return tensor

    params = list(model.parameters())  # saved weights (and their bf16 copies' sources) are not activations
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), torch.autocast("cpu", dtype=torch.bfloat16):
        model(x, timestep, text, return_dict=False)
    weights = {p.untyped_storage().data_ptr() for p in params}
    return sum(n for ptr, n in seen.items() if ptr not in weights)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tokens", type=int, nargs=3, default=[368, 736, 1472])
    args = parser.parse_args()
    per_block = {}
    for tokens in args.tokens:
        one, two = saved_bytes(1, tokens), saved_bytes(2, tokens)
        per_block[tokens] = two - one
        print(f"{tokens} video tokens: 1 block {one / 2**20:.0f} MiB, 2 blocks {two / 2**20:.0f} MiB saved; "
              f"one block {per_block[tokens] / 2**20:.1f} MiB", flush=True)
    tokens = sorted(per_block)
    design = np.array([[1.0, s] for s in tokens])
    measured = np.array([per_block[s] for s in tokens], dtype=float)
    (c, a), *_ = np.linalg.lstsq(design, measured, rcond=None)
    misfit = np.max(np.abs(design @ np.array([c, a]) - measured) / measured)
    block = a * FULL_VIDEO_TOKENS
    print(f"\nper block: {c / 2**20:.0f} MiB of bf16 weight copies (any token count) + {a / 2**10:.0f} KiB per video "
          f"token ({a / DIM:.1f} bytes x width); the line misses the measurements by at most {misfit:.1%}")
    print(f"activations of one block at {FULL_VIDEO_TOKENS} video tokens: {block / 2**30:.2f} GiB; "
          f"{LAYERS} blocks without checkpointing: {LAYERS * block / 2**30:.1f} GiB per sample "
          f"(+ {LAYERS * c / 2**30:.1f} GiB of bf16 weight copies under torch.autocast)")
    kept = LAYERS * FULL_VIDEO_TOKENS * DIM * 4  # each block's float32 input
    print(f"with activation checkpointing: {kept / 2**30:.2f} GiB of block inputs + {(block + c) / 2**30:.2f} GiB "
          f"while one block is recomputed = {(kept + block + c) / 2**30:.1f} GiB per sample")

if __name__ == "__main__":
    main()
