"""The Vidar policy's costs: K candidates in one batch, each reranker's latency, planning vs execution time.

1. Sampling K = 3 candidates in one batched call vs K = 1 vs three sequential K = 1 calls (the tiny DiT of the
   embedded default, random init, Euler with guidance), with the FLOP/s each reaches against the
   machine's float32 matrix-multiply peak, so a saturated machine shows itself.
2. Each reranker's latency per decision on K = 3 candidates (`vlm` is network-bound and not timed here).
3. One planning round of the policy split into generation, reranking and decoding, against the time the
   chunk it plans takes to execute at 50 Hz, and the process's peak memory.

Run: python bench/bench_policy.py [--frames 8 --fps 10 --height 72 --width 64 --steps 20 --repeats 3]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from vidar.backbones.tiny_dit import TinyDiT
from vidar.embodiment import ALOHA
from vidar.idm.resnet import ResNetIDM
from vidar.policies.frames import FrameDecoder, steps_of
from vidar.rerank import Candidates
from vidar.rerank.action import ActionReranker
from vidar.rerank.heuristic import HeuristicReranker
from vidar.video.pipeline import VideoPipeline


def timed(fn, repeats: int) -> float:
    """Median seconds of `repeats` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def matmul_peak(n: int = 2048, tries: int = 10) -> float:
    """Best FLOP/s of float32 n x n matrix multiplies on this machine."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = float("inf")
    for _ in range(tries):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


def velocity_flops(backbone: TinyDiT, batch: int, frames: int, height: int, width: int) -> float:
    """FLOPs of one velocity call on `batch` rows (attention counted through the math kernel)."""
    x = torch.randn(batch, 3, frames, height, width)
    t = torch.rand(batch, frames)
    text = backbone.encode_text(["a task"] * batch)
    with torch.nn.attention.sdpa_kernel(torch.nn.attention.SDPBackend.MATH), FlopCounterMode(display=False) as counter:
        backbone.velocity(x, t, text)
    return float(counter.get_total_flops())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--height", type=int, default=72)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--guidance", type=float, default=2.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.manual_seed(0)
    backbone = TinyDiT().eval()  # the embedded default: dim 192, depth 4, patches 1x8x8
    pipeline = VideoPipeline(backbone, steps=args.steps, guidance_scale=args.guidance, shift=3.0)
    first = torch.rand(1, 3, args.height, args.width) * 2 - 1
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; tiny DiT, {args.frames} frames of "
          f"{args.height}x{args.width}, {args.steps} Euler steps, guidance {args.guidance} (2 rows a candidate)")

    # 1. K in one batch vs sequential calls
    peak = matmul_peak()
    rows_per_candidate = 2 if pipeline.guided else 1
    nfe = args.steps
    one = timed(lambda: pipeline(first, ["task"], args.frames, [0]), args.repeats)
    three = timed(lambda: pipeline(first, ["task"], args.frames, [0, 1, 2]), args.repeats)
    sequential = timed(lambda: [pipeline(first, ["task"], args.frames, [k]) for k in range(3)], args.repeats)
    print(f"\nmatmul peak fp32 {peak / 1e9:.0f} GFLOP/s")
    print("| sampling | s | vs K=1 | GFLOP | FLOP/s / matmul peak |")
    print("|---|---|---|---|---|")
    for name, seconds, candidates in (("K=1", one, 1), ("K=3, one batch", three, 3), ("3 x K=1, sequential", sequential, 3)):
        flops = nfe * velocity_flops(backbone, rows_per_candidate * (candidates if "batch" in name else 1),
                                     args.frames, args.height, args.width) * (3 if "sequential" in name else 1)
        print(f"| {name} | {seconds:.3f} | {seconds / one:.2f} | {flops / 1e9:.1f} | {flops / seconds / peak:.1%} |")

    # 2. reranker latency per decision
    videos = pipeline(first, ["task"], args.frames, [0, 1, 2])[0]
    idm = ResNetIDM(depth=18).eval()
    idm.normalizer.fit(torch.randn(64, 14))
    decoder = FrameDecoder(idm)
    rerankers = {"heuristic": HeuristicReranker(), "action (ResNet-18 IDM decodes all 3)": ActionReranker()}
    try:
        rerankers["clip (ViT-B/32 size, random init)"] = _random_clip()
    except Exception as exc:  # transformers missing or changed: say so, time the others
        print(f"clip not timed: {exc}")
    print("\n| reranker | ms per decision (K=3) |")
    print("|---|---|")
    for name, reranker in rerankers.items():
        def decide(reranker=reranker):
            return reranker.rank(Candidates(videos, first[0], "task", args.fps, ALOHA, decode=decoder))
        print(f"| {name} | {1000 * timed(decide, args.repeats):.1f} |")

    # 3. one planning round vs the execution of its chunk
    from vidar.policies.vidar import VidarPolicy

    policy = VidarPolicy(pipeline, decoder, HeuristicReranker(), args.height, args.width, args.frames, args.fps,
                         candidates=3, mode="receding_horizon")
    images = {name: (torch.rand(120, 160, 3) * 255).to(torch.uint8).numpy() for name in ALOHA.camera_names}
    plans = [policy.plan(images, "task") for _ in range(args.repeats + 1)][1:]
    timing = {k: statistics.median(p.timing[k] for p in plans) for k in plans[0].timing}
    execute = policy.execute_steps / 50.0
    open_loop = steps_of(args.frames - 1, args.fps) / 50.0
    print(f"\nplanning one chunk at K=3 (heuristic): generation {timing['generation']:.3f} s, rerank "
          f"{timing['rerank']:.3f} s, decode {timing['decode']:.3f} s, total {timing['total']:.3f} s")
    print(f"the chunk it plans runs {execute:.2f} s at 50 Hz (receding horizon, {policy.execute_frames} frames; "
          f"open loop {open_loop:.2f} s): planning / execution = {timing['total'] / execute:.2f} "
          f"(open loop {timing['total'] / open_loop:.2f})")
    print(f"peak memory of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


def _random_clip():
    """A CLIP reranker of ViT-B/32's size with random weights, saved to a temporary folder first."""
    import json
    import tempfile
    from pathlib import Path

    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    from vidar.rerank.clip import ClipReranker

    folder = Path(tempfile.mkdtemp())
    chars = list("abcdefghijklmnopqrstuvwxyz0123456789.,'!?-")
    vocab = {t: i for i, t in enumerate([*chars, *(c + "</w>" for c in chars), "<|startoftext|>", "<|endoftext|>"])}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt")).save_pretrained(folder)
    config = CLIPConfig(text_config={"vocab_size": len(vocab), "bos_token_id": len(vocab) - 2,
                                     "eos_token_id": len(vocab) - 1}, vision_config={"patch_size": 32})
    CLIPModel(config).save_pretrained(folder)
    return ClipReranker(pretrained=str(folder), device="cpu")


if __name__ == "__main__":
    main()
