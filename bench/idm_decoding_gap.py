"""How well an IDM reads the frames the policy gives it: held-out real frames, their round trip through the video
model's codec, and the frames the video model imagines from each clip's first frame.

For each held-out clip of the run's target data (the run's `data.val_episodes` last episodes, `--clips` evenly
spread clips each, the run's clip length and frame rate), every IDM (`--idm-run NAME=RUN`; the run's own as
`run`) predicts the action of frames 1..T-1 of three versions of the clip, scored by mean L1 against the
recorded actions (real units):
- real: the rendered frames;
- codec: decode(encode(frame)) through the latent backbone's frozen autoencoder (absent for a pixel backbone);
- imagined: the video model's sample from the clip's first frame and prompt (the policy's sampler: UniPC,
  `--steps` steps, the run's guidance and shift; `--samples` seeds per clip). The imagined future may leave
  the recorded one (the expert's motion is not the only plausible one), so this L1 is an upper bound on the
  decoding error; every IDM reads the same imagined frames, so the IDMs' differences are paired. A video model
  trained with `video.state_conditioning` samples from each clip's first joint state too.
The imagined frames' PSNR against the real ones is printed once. Nothing here trains; CPU threads are torch's.

Run: python bench/idm_decoding_gap.py --run RUN [--idm-run rt=IDM_RUN ...] [--clips 4 --samples 1 --steps 10]
"""

from __future__ import annotations

import argparse
import time

import torch

from vidar.data.datamodule import VideoDataModule
from vidar.data.sources import target_source
from vidar.runs import load_idm, load_video, run_embodiment


def clips(run: str, cfg, per_episode: int) -> list[dict]:
    """The run's held-out clips (fixed, evenly spread starts) with their recorded actions."""
    d = cfg.data
    data = VideoDataModule([target_source(d)], num_frames=d.num_frames, fps=d.fps, height=d.height, width=d.width,
                           batch_size=1, val_episodes=d.val_episodes, samples_per_episode=per_episode,
                           embodiment=run_embodiment(run, cfg))
    data.setup()
    if data.val_set is None:
        raise SystemExit(f"{run} holds out no episodes (data.val_episodes=0): no clips to score on")
    items = [data.val_set[i] for i in range(len(data.val_set))]
    if "actions" not in items[0]:
        raise SystemExit(f"the clips of {run} carry no actions: nothing to score an IDM against")
    return items


def versions(module, items: list[dict], samples: int, steps: int) -> tuple[dict[str, torch.Tensor], float]:
    """Frames 1..T-1 of every clip as [N, 3, H, W] per version (the imagined ones `samples` times as many, clip by
    clip), and the imagined frames' PSNR."""
    backbone = module.backbone
    real = torch.stack([item["video"] for item in items])  # [B, T, 3, H, W]
    out = {"real": real[:, 1:].flatten(0, 1)}
    codec = getattr(backbone, "codec", None)
    with torch.no_grad():
        if codec is not None:
            out["codec"] = codec.decode(codec.encode(out["real"])).clamp(-1, 1)
        pipeline = module.pipeline(steps=steps, sampler="unipc")
        states = torch.stack([item["qpos"][0] for item in items]) if pipeline.uses_state else None
        imagined = pipeline(real[:, 0], [item["prompt"] for item in items], real.shape[1],
                            seeds=list(range(samples)), states=states)  # [B, K, T, 3, H, W]
    out["imagined"] = imagined[:, :, 1:].flatten(0, 2)
    error = ((out["imagined"] - real[:, 1:].repeat_interleave(samples, 0).flatten(0, 1)) ** 2).flatten(1).mean(1)
    psnr = float((10 * torch.log10(4 / error.clamp_min(1e-10))).mean())
    return out, psnr


def measure(run: str, idms: dict[str, str], per_episode: int = 4, samples: int = 1,
            steps: int = 10) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """({clips, frames, psnr, sample_s}, IDM name -> version -> mean L1 of frames 1..T-1)."""
    torch.manual_seed(0)
    module, cfg = load_video(run, device="cpu")
    items = clips(run, cfg, per_episode)
    start = time.perf_counter()
    frames, psnr = versions(module, items, samples, steps)
    info = {"clips": len(items), "frames": items[0]["video"].shape[0], "psnr": psnr,
            "sample_s": time.perf_counter() - start}
    actions = torch.stack([item["actions"] for item in items])[:, 1:].float()  # [B, T - 1, A]
    targets = {version: (actions.repeat_interleave(samples, 0) if version == "imagined" else actions).flatten(0, 1)
               for version in frames}
    table = {}
    for name, idm_run in idms.items():
        model, _ = load_idm(idm_run, device="cpu")
        table[name] = {version: float((model.predict(batch) - targets[version]).abs().mean())
                       for version, batch in frames.items()}
    return info, table


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="the run with the video model, its codec and its data")
    parser.add_argument("--idm-run", action="append", default=[], help="NAME=RUN: another run's IDM, scored too")
    parser.add_argument("--clips", type=int, default=4, help="evenly spread clips per held-out episode")
    parser.add_argument("--samples", type=int, default=1, help="imagined samples (seeds) per clip")
    parser.add_argument("--steps", type=int, default=10, help="UniPC sampling steps (the recipe's policy: 10)")
    args = parser.parse_args(argv)
    idms = {"run": args.run}
    for entry in args.idm_run:
        name, _, run = entry.partition("=")
        if not (name and run) or name in idms:
            raise SystemExit(f"--idm-run {entry!r}: give NAME=RUN with a new NAME, RUN a run with an idm/ stage")
        idms[name] = run
    info, table = measure(args.run, idms, args.clips, args.samples, args.steps)
    print(f"{info['clips']} held-out clips of {info['frames']} frames, {args.samples} imagined sample(s) each: "
          f"imagined PSNR {info['psnr']:.2f} dB ({info['sample_s']:.0f} s to sample)")
    versions_ = list(next(iter(table.values())))
    print("| IDM | " + " | ".join(f"L1 {v}" for v in versions_) + " |")
    print("|---|" + "---|" * len(versions_))
    for name, cells in table.items():
        print(f"| {name} ({idms[name]}) | " + " | ".join(f"{cells[v]:.4f}" for v in versions_) + " |")


if __name__ == "__main__":
    main()
