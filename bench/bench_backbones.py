"""Backbone costs: tiny presets measured on CPU, real presets counted from the models themselves.

1. Tiny presets (tiny_dit, wan22 tiny, hunyuan tiny): time of one training step (flow loss, backward,
   AdamW step) on CPU and the process's peak resident memory, each preset in its own subprocess.
2. Real presets (wan22 ti2v_5b, hunyuan i2v_13b): parameter counts of every part, built on the meta
   device from the same configs the adapters use (no weights needed), and the FLOPs of one training
   sample at 61 frames of 640x736: the transformer's forward and backward run on meta tensors under
   torch's FlopCounterMode (matmuls, convolutions and attention counted from their shapes), the frozen
   VAE encoder and text encoders forward only. With `video.encoding_cache` the encoders run once per
   clip, so the steady-state step is the transformer alone.
3. What that implies for the paper's schedule, 10,000 embodied pre-training + 12,000 fine-tuning steps
   at batch 128, in H100 GPU-hours at a stated model-FLOP utilisation (bf16 dense peak 989 TFLOP/s).

Run: python bench/bench_backbones.py [--steps 3] [--mfu 0.4] [--skip-tiny] [--skip-real]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

FRAMES, HEIGHT, WIDTH = 61, 640, 736  # 7.5 s at 8 fps + the observation; 640x720 padded to a multiple of 32
PAPER_STEPS, PAPER_BATCH = 10_000 + 12_000, 128
H100_BF16_PEAK = 989e12  # dense bf16 FLOP/s of an H100 SXM

# --- 1. tiny presets on CPU -----------------------------------------------------------------------

TINY = {  # backbone, its params, clip shape (frames, height, width) that the backbone accepts
    "tiny_dit": ("tiny_dit", {}, (8, 72, 64)),
    "wan22 tiny": ("wan22", {"preset": "tiny"}, (9, 96, 64)),
    "hunyuan tiny": ("hunyuan", {"preset": "tiny"}, (9, 96, 64)),
}


def tiny_step(name: str, steps: int) -> dict:
    """Seconds per training step and peak RSS of one tiny preset (run in a fresh process)."""
    from vidar import registry
    from vidar.video.module import VideoDiffusionModule

    backbone_name, params, (frames, height, width) = TINY[name]
    torch.manual_seed(0)
    backbone = registry.load("backbone", backbone_name)(**params)
    module = VideoDiffusionModule(backbone, lr=1e-4)
    optimizer = torch.optim.AdamW(list(backbone.trainable_parameters()), lr=1e-4)
    video = torch.rand(2, frames, 3, height, width) * 2 - 1
    prompts = ["pick up the cube", "pick up the cube"]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for _ in range(steps + 1):  # the first step warms up
        start = time.perf_counter()
        loss = module.flow_loss(video, prompts)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    trainable = sum(p.numel() for p in backbone.trainable_parameters())
    return {"preset": name, "clip": f"2 x {frames} x {height}x{width}", "step_s": min(times[1:]),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_before_mb": before / 1024, "trainable_m": trainable / 1e6}


def measure_tiny(steps: int) -> list[dict]:
    rows = []
    for name in TINY:
        out = subprocess.run([sys.executable, __file__, "--tiny-one", name, "--steps", str(steps)],
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return rows


# --- 2. real presets, counted on the meta device --------------------------------------------------


def count(module: torch.nn.Module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e9


def flops(fn) -> float:
    """FLOPs of `fn()` under FlopCounterMode (on meta tensors nothing is computed)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def wan22_figures() -> dict:
    from diffusers import AutoencoderKLWan, WanTransformer3DModel
    from transformers import UMT5Config, UMT5EncoderModel

    from vidar.backbones.wan22 import MAX_TEXT_TOKENS, TI2V_5B_TRANSFORMER, TI2V_5B_VAE

    with torch.device("meta"):
        transformer = WanTransformer3DModel(**TI2V_5B_TRANSFORMER)
        vae = AutoencoderKLWan(**TI2V_5B_VAE)
        # UMT5-XXL's encoder, as in Wan-AI/Wan2.2-TI2V-5B-Diffusers text_encoder/config.json
        text = UMT5EncoderModel(UMT5Config(vocab_size=256384, d_model=4096, d_kv=64, d_ff=10240, num_layers=24,
                                           num_heads=64, feed_forward_proj="gated-gelu"))
        latent = (1, 48, (FRAMES - 1) // 4 + 1, HEIGHT // 16, WIDTH // 16)
        x, tokens = torch.randn(latent), MAX_TEXT_TOKENS["ti2v_5b"]
        timestep = torch.zeros(1, latent[2] * (latent[3] // 2) * (latent[4] // 2))
        context = torch.randn(1, tokens, 4096)

        def train_step():
            transformer(x, timestep, context, return_dict=False)[0].float().square().mean().backward()

        video = torch.randn(1, 3, FRAMES, HEIGHT, WIDTH)
        figures = {
            "backbone": "wan22 ti2v_5b", "transformer_b": count(transformer), "vae_b": count(vae),
            "text_b": count(text), "latent": latent,
            "video_tokens": timestep.shape[1], "text_tokens": tokens,
            "transformer_step_tflop": flops(train_step) / 1e12,
            "vae_encode_tflop": flops(lambda: vae.encode(video)) / 1e12,
            "text_tflop": flops(lambda: text(torch.zeros(1, tokens, dtype=torch.long))) / 1e12,
        }
    return figures


def hunyuan_figures() -> dict:
    from diffusers import AutoencoderKLHunyuanVideo, HunyuanVideoTransformer3DModel
    from transformers import CLIPTextConfig, CLIPTextModel, LlamaConfig, LlamaModel

    from vidar.backbones.hunyuan import CLIP_TOKENS, I2V_13B_TRANSFORMER, MAX_TEXT_TOKENS

    with torch.device("meta"):
        transformer = HunyuanVideoTransformer3DModel(**I2V_13B_TRANSFORMER)
        vae = AutoencoderKLHunyuanVideo()  # diffusers' defaults are HunyuanVideo's VAE
        # LLaVA-Llama-3-8B's language model and CLIP-L's text tower (the vision tower is not used)
        llama = LlamaModel(LlamaConfig(vocab_size=128320, hidden_size=4096, intermediate_size=14336,
                                       num_hidden_layers=32, num_attention_heads=32, num_key_value_heads=8))
        clip = CLIPTextModel(CLIPTextConfig(hidden_size=768, intermediate_size=3072, num_hidden_layers=12,
                                            num_attention_heads=12, projection_dim=768))
        latent = (1, 16, (FRAMES - 1) // 4 + 1, HEIGHT // 8, WIDTH // 8)
        x, tokens = torch.randn(latent), MAX_TEXT_TOKENS["i2v_13b"]
        timestep = torch.zeros(1)
        context, mask, pooled = torch.randn(1, tokens, 4096), torch.ones(1, tokens), torch.randn(1, 768)
        guidance = torch.full((1,), 6000.0)

        def train_step():
            out = transformer(x, timestep, context, mask, pooled, guidance, return_dict=False)[0]
            out.float().square().mean().backward()

        video = torch.randn(1, 3, FRAMES, HEIGHT, WIDTH)
        figures = {
            "backbone": "hunyuan i2v_13b", "transformer_b": count(transformer), "vae_b": count(vae),
            "text_b": count(llama) + count(clip), "latent": latent,
            "video_tokens": latent[2] * (latent[3] // 2) * (latent[4] // 2), "text_tokens": tokens,
            "transformer_step_tflop": flops(train_step) / 1e12,
            "vae_encode_tflop": flops(lambda: vae.encode(video)) / 1e12,
            "text_tflop": (flops(lambda: llama(torch.zeros(1, tokens + 95, dtype=torch.long)))
                           + flops(lambda: clip(torch.zeros(1, CLIP_TOKENS, dtype=torch.long)))) / 1e12,
        }
    return figures


def gpu_hours(step_tflop_per_sample: float, mfu: float) -> float:
    total = step_tflop_per_sample * 1e12 * PAPER_BATCH * PAPER_STEPS
    return total / (H100_BF16_PEAK * mfu) / 3600


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--mfu", type=float, default=0.4, help="model-FLOP utilisation assumed for GPU-hours")
    parser.add_argument("--skip-tiny", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--tiny-one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.tiny_one:
        print(json.dumps(tiny_step(args.tiny_one, args.steps)))
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if not args.skip_tiny:
        print("\n| tiny preset | clip (batch x frames x HxW) | trainable params | step (s) | peak RSS (MB) "
              "| RSS after building, before training (MB) |")
        print("|---|---|---|---|---|---|")
        for r in measure_tiny(args.steps):
            print(f"| {r['preset']} | {r['clip']} | {r['trainable_m']:.2f}M | {r['step_s']:.3f} | "
                  f"{r['peak_rss_mb']:.0f} | {r['rss_before_mb']:.0f} |")
    if not args.skip_real:
        print(f"\nReal presets at {FRAMES} frames of {HEIGHT}x{WIDTH}, per training sample "
              f"(GPU-hours: {PAPER_STEPS:,} steps x batch {PAPER_BATCH}, H100 bf16 at {args.mfu:.0%} MFU):")
        print("| preset | transformer / VAE / text params (B) | latent | video + text tokens | transformer "
              "fwd+bwd (TFLOP) | VAE encode (TFLOP) | text encode (TFLOP) | H100-hours (transformer) | "
              "H100-hours (+ encoders, no cache) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for f in (wan22_figures(), hunyuan_figures()):
            encoders = f["vae_encode_tflop"] + f["text_tflop"]
            print(f"| {f['backbone']} | {f['transformer_b']:.2f} / {f['vae_b']:.2f} / {f['text_b']:.2f} | "
                  f"{'x'.join(map(str, f['latent'][1:]))} | {f['video_tokens']} + {f['text_tokens']} | "
                  f"{f['transformer_step_tflop']:.1f} | {f['vae_encode_tflop']:.1f} | {f['text_tflop']:.2f} | "
                  f"{gpu_hours(f['transformer_step_tflop'], args.mfu):,.0f} | "
                  f"{gpu_hours(f['transformer_step_tflop'] + encoders, args.mfu):,.0f} |")


if __name__ == "__main__":
    main()
