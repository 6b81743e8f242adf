"""One accelerator check of at most 8 minutes: what the CPU figures cannot say about a GPU.

1. The CPU recipe's training speed there (`experiment=cpu_policy`'s video model as that config composes it: the
   tiny DiT with two frames a token in the latent space of a frame autoencoder, random init; a batch of its
   clips; fp32 and bf16 autocast), and how many steps its time-budgeted video stage would train there.
2. bf16 train-step model-FLOP utilisation of the Wan2.2 TI2V-5B transformer at real width (24 heads of 128,
   FFN 14,336; random init, bf16 weights and AdamW), at 61 frames of 640x736 (48x16x40x46 latents, 7,360
   tokens) with 512 text tokens, with as many of its 30 blocks as fit in memory. FLOPs are counted by
   torch's FlopCounterMode over the same step; the peak is the device's dense bf16 rate (`--peak-tflops`,
   989 for an H100 SXM).
3. Sampling K = 1 against K = 3 candidates in one batched call: 10 steps with guidance (two network rows per
   candidate) through that transformer, and through the recipe's tiny DiT pipeline.

Every part stops when the budget (`--budget-s`, 480 by default) would be passed, and says so. `--tiny`
runs the same code at tiny sizes (the tests run it on CPU, so the script is known to work).

Run: python bench/device_check.py [--tiny] [--budget-s 480] [--out device_check.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

REAL = {"frames": 61, "height": 640, "width": 736, "text_tokens": 512, "blocks": (30, 24, 16, 12, 8, 4, 2, 1)}
TINY = {"frames": 5, "height": 64, "width": 64, "text_tokens": 8, "blocks": (2, 1)}


class Budget:
    """Seconds left of the whole check."""

    def __init__(self, seconds: float) -> None:
        self.end = time.perf_counter() + seconds

    def left(self) -> float:
        return self.end - time.perf_counter()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> float:
    """Median seconds of `repeats` calls after one warm-up call."""
    fn()
    sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


# --- 1. the CPU recipe's tiny DiT ------------------------------------------------------------------

TINY_RECIPE = ["backbone.params.dim=32", "backbone.params.depth=1", "backbone.params.heads=2",
               "backbone.params.text_dim=16", "backbone.params.text_layers=1", "backbone.autoencoder.width=4"]


def recipe_config(tiny: bool):
    """`experiment=cpu_policy` composed as `train` composes it (at tiny width with `tiny`), so the check measures
    the recipe's sizes, clip shape and minutes as they are configured."""
    from hydra import compose, initialize_config_dir

    from vidar.paths import config_dir

    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose("train", overrides=["experiment=cpu_policy", *(TINY_RECIPE if tiny else [])])


def recipe_module(cfg):
    """The recipe's video model, randomly initialised: its autoencoder (the config's sizes) saved to a temporary
    file for the latent backbone to load, as the run's autoencoder stage would leave it."""
    import tempfile
    from pathlib import Path

    from omegaconf import open_dict

    from vidar.backbones.frame_autoencoder import FrameAutoencoder, FrameAutoencoderModule
    from vidar.checkpoints import save_weights
    from vidar.runs import video_model

    sizes = cfg.backbone.autoencoder
    codec = FrameAutoencoder(width=sizes.width, latent_channels=sizes.latent_channels, levels=sizes.levels)
    with tempfile.TemporaryDirectory() as folder:
        weights = Path(folder) / "autoencoder.safetensors"
        save_weights(FrameAutoencoderModule(codec, 1.0, 0, 0.0), weights, codec.identity)
        with open_dict(cfg):
            cfg.backbone.pretrained = str(weights)
        return video_model(folder, cfg)


def recipe_training(device: torch.device, cfg, steps: int) -> dict:
    """Seconds per training step of the recipe's video model on a batch of its clips, fp32 and bf16 autocast,
    and the steps its time-budgeted video stage would train at that speed (16,883 in 90 minutes on 2 AMD EPYC
    cores, docs/results/policy.md)."""
    data, minutes = cfg.data, float(cfg.stage.finetune.max_minutes)
    figures = {"config": {"patch_size": list(cfg.backbone.params.patch_size), "dim": cfg.backbone.params.dim,
                          "depth": cfg.backbone.params.depth, "clip": [data.batch_size, data.num_frames, 3, data.height,
                                                                       data.width], "video_minutes": minutes}}
    for precision in ("fp32", "bf16"):
        module = recipe_module(cfg).to(device)
        optimizer = torch.optim.AdamW(module.backbone.trainable_parameters(), lr=cfg.backbone.optim.lr)
        video = torch.rand(data.batch_size, data.num_frames, 3, data.height, data.width, device=device) * 2 - 1
        prompts = ["transfer the cube"] * data.batch_size

        def step() -> None:
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss = module.flow_loss(video, prompts)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

        seconds = timed(lambda: [step() for _ in range(steps)], device, 1) / steps
        figures[precision] = {"s_per_step": seconds, "steps_in_video_stage": int(minutes * 60 / seconds)}
    return figures


def recipe_sampling(device: torch.device, cfg, repeats: int) -> dict:
    """K = 1 vs K = 3 in one batched call of the recipe's pipeline (10 UniPC steps, guidance 2)."""
    module = recipe_module(cfg).to(device).eval()
    pipeline = module.pipeline()
    first = torch.rand(1, 3, cfg.data.height, cfg.data.width, device=device) * 2 - 1
    out = {}
    for k in (1, 3):
        with torch.no_grad():
            out[f"k{k}_s"] = timed(lambda: pipeline(first, ["transfer the cube"], cfg.data.num_frames,
                                                    seeds=list(range(k))), device, repeats)
    out["k3_over_k1"] = out["k3_s"] / out["k1_s"]
    return out


# --- 2 and 3. the Wan2.2 TI2V-5B transformer at real width ------------------------------------------

def wan_transformer(blocks: int, tiny: bool, device: torch.device):
    from diffusers import WanTransformer3DModel

    from vidar.backbones.wan22 import TI2V_5B_TRANSFORMER, TINY_TRANSFORMER

    config = {**(TINY_TRANSFORMER if tiny else TI2V_5B_TRANSFORMER), "num_layers": blocks}
    return WanTransformer3DModel(**config).to(device=device, dtype=torch.bfloat16)


def wan_inputs(model, sizes: dict, batch: int, device: torch.device):
    config = model.config
    latent = (batch, config.in_channels, (sizes["frames"] - 1) // 4 + 1, sizes["height"] // 16, sizes["width"] // 16)
    x = torch.randn(latent, device=device, dtype=torch.bfloat16)
    tokens = latent[2] * (latent[3] // 2) * (latent[4] // 2)
    timestep = torch.zeros(batch, tokens, device=device)
    context = torch.randn(batch, sizes["text_tokens"], config.text_dim, device=device, dtype=torch.bfloat16)
    return x, timestep, context


def wan_train_step(model, inputs, optimizer) -> None:
    x, timestep, context = inputs
    out = model(x, timestep, context, return_dict=False)[0]
    out.float().square().mean().backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def out_of_memory(error: BaseException) -> bool:
    return isinstance(error, torch.OutOfMemoryError) or "out of memory" in str(error).lower()


def wan_mfu(device: torch.device, sizes: dict, tiny: bool, peak: float, repeats: int, budget: Budget) -> dict:
    """bf16 train-step MFU with the most blocks that fit (tried from the most down)."""
    for blocks in sizes["blocks"]:
        if budget.left() < 60 and not tiny:
            return {"skipped": f"budget: {budget.left():.0f} s left"}
        model = optimizer = None
        try:
            model = wan_transformer(blocks, tiny, device)
            optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5)
            inputs = wan_inputs(model, sizes, 1, device)
            with FlopCounterMode(display=False) as counter:
                wan_train_step(model, inputs, optimizer)
            flops = counter.get_total_flops()
            seconds = timed(lambda: wan_train_step(model, inputs, optimizer), device, repeats)
            memory = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
            return {"blocks": blocks, "of_blocks": 30, "params_b": sum(p.numel() for p in model.parameters()) / 1e9,
                    "tokens": inputs[1].shape[1], "s_per_step": seconds, "tflop_per_step": flops / 1e12,
                    "mfu": flops / seconds / peak, "peak_tflops": peak / 1e12, "max_memory_gib": memory}
        except Exception as error:  # noqa: BLE001 - out of memory: fewer blocks
            if not out_of_memory(error):
                raise
            del model, optimizer
            if device.type == "cuda":
                torch.cuda.empty_cache()
    return {"skipped": "not even one block fits"}


def wan_sampling(device: torch.device, sizes: dict, tiny: bool, blocks: int, repeats: int, steps: int = 10) -> dict:
    """K = 1 vs K = 3 candidates in one batched call: `steps` denoising steps with guidance (2 rows each)."""
    model = wan_transformer(blocks, tiny, device).eval()
    out = {"blocks": blocks}
    for k in (1, 3):
        inputs = wan_inputs(model, sizes, 2 * k, device)

        def sample() -> None:
            x, timestep, context = inputs
            with torch.no_grad():
                for _ in range(steps):
                    x = x - 0.1 * model(x, timestep, context, return_dict=False)[0]

        out[f"k{k}_s"] = timed(sample, device, repeats)
    out["k3_over_k1"] = out["k3_s"] / out["k1_s"]
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (CPU test of the script)")
    parser.add_argument("--budget-s", type=float, default=480.0)
    parser.add_argument("--peak-tflops", type=float, default=989.0, help="dense bf16 peak of the device")
    parser.add_argument("--out", default="device_check.json")
    args = parser.parse_args(argv)
    budget = Budget(args.budget_s)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    sizes, repeats = (TINY, 1) if args.tiny else (REAL, 3)
    report: dict = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
                    "torch": torch.__version__, "tiny": args.tiny}
    recipe = recipe_config(args.tiny)  # composed once: both parts measure the same config
    report["recipe_training"] = recipe_training(device, recipe, steps=2 if args.tiny else 20)
    report["recipe_sampling"] = recipe_sampling(device, recipe, repeats)
    report["wan22_train_mfu"] = wan_mfu(device, sizes, args.tiny, args.peak_tflops * 1e12, repeats, budget)
    blocks = report["wan22_train_mfu"].get("blocks")
    if blocks is None or (budget.left() < 90 and not args.tiny):
        report["wan22_sampling"] = {"skipped": f"budget: {budget.left():.0f} s left" if blocks else "no block fits"}
    else:
        report["wan22_sampling"] = wan_sampling(device, sizes, args.tiny, blocks, repeats)
    report["wall_s"] = args.budget_s - budget.left()
    with open(args.out, "w") as handle:
        json.dump(report, handle, indent=2)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
