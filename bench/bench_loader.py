"""Peak memory and clips/s of a 4-worker DataLoader over ClipDataset: whole cached episodes vs per-clip reads.

Writes N full-size episodes (three 480x640 cameras, gzip, one frame per chunk, as `write_episode` stores
them; a smooth moving pattern, so gzip has something to compress) and loads clips of their 640x720
(width x height) aggregated frames with 4 workers, in three ways:

- `whole episodes`: the old default, every episode a worker touches aggregated and kept (reproduced with
  an episode_cache_mb budget bigger than the whole data set, so nothing is ever dropped);
- `frames per clip`: the new default (episode_cache_mb 0), only each clip's frames read from the file;
- `LRU N MB`: whole episodes kept up to N MB per worker (episode_cache_mb N).

With `--ways formats` the same episodes are read from two formats instead, both per clip: the ACT HDF5
files, and a LeRobot v3.0 folder converted from them with `vidar convert` (AV1, LeRobot's defaults:
several episodes per parquet and per mp4, frames decoded by timestamp).

With `--ways embodiments` a mixture of three robots is read per clip next to ALOHA alone: the same number
of episodes split in three, ALOHA (three 480x640 cameras, 14 actions), a 6-dim single arm (`front` and
`wrist` cameras at 480x640) and a 26-dim humanoid (one 480x640 `cam_high`), the latter two recorded with
their specs in the files, each aggregated into its own unified frame and prompt, sampled uniformly.

Each way runs in a fresh process of its own (so no way inherits another's heap into its forked workers),
over the same shuffled clips. Memory is sampled every 50 ms over the main process and its workers: the
sum of RSS (shared pages counted once per process) and the sum of PSS (shared pages split between them).

Run: python bench/bench_loader.py [--episodes 50 --steps 50 --batches 60 --root DIR] [--ways formats|embodiments]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

CAM_H, CAM_W, AGG_H, AGG_W = 480, 640, 720, 640  # a real ALOHA's cameras; the unified frame at full scale
CAMS = ("top", "left_wrist", "right_wrist")
STORED_FPS = 10.0  # what `vidar collect` stores (50 Hz / frame_stride 5); --stored-fps changes it


def frames(episode: int, camera: int, steps: int) -> np.ndarray:
    """uint8 [steps, 480, 640, 3]: smooth gradients drifting over time, different per episode and camera."""
    y = np.linspace(0, 1, CAM_H, dtype=np.float32)[:, None, None]
    x = np.linspace(0, 1, CAM_W, dtype=np.float32)[None, :, None]
    ch = np.arange(3, dtype=np.float32)[None, None, :]
    phase = 0.37 * episode + 1.3 * camera
    out = np.empty((steps, CAM_H, CAM_W, 3), np.uint8)
    for t in range(steps):
        s = phase + 0.15 * t
        value = 128 + 60 * np.sin(6 * x + 4 * y + s + ch) + 50 * np.cos(5 * y - 3 * x + 0.7 * s - ch)
        out[t] = np.clip(value, 0, 255).astype(np.uint8)
    return out


def write_data(root: Path, episodes: int, steps: int, fps: float = STORED_FPS) -> list[Path]:
    """The benchmark's episode files in `root` (made once, reused when already there)."""
    from vidar.data.episode import Episode
    from vidar.data.hdf5 import read_episode_meta, write_episode
    from vidar.errors import DataError

    def complete(path: Path) -> bool:
        """An episode of `steps` steps is there (a broken file from an interrupted run is rewritten)."""
        try:
            return path.exists() and read_episode_meta(path)["num_steps"] == steps
        except DataError:
            return False

    paths = [root / f"episode_{i:04d}.hdf5" for i in range(episodes)]
    missing = [path for path in paths if not complete(path)]
    if missing:
        bound = len(missing) * steps * len(CAMS) * CAM_H * CAM_W * 3  # uncompressed: gzip only shrinks it
        free = shutil.disk_usage(root).free
        if bound > 10e9 or bound > free - 2e9:
            sys.exit(f"{len(missing)} episodes of {steps} steps may take up to {bound / 1e9:.1f} GB, "
                     f"{free / 1e9:.1f} GB free in {root} (limit 10 GB): use fewer --episodes / --steps")
        print(f"writing {len(missing)} episodes of {steps} steps to {root} (up to {bound / 1e9:.1f} GB)...", flush=True)
    start = time.perf_counter()
    for path in missing:
        i = paths.index(path)
        views = {cam: frames(i, c, steps) for c, cam in enumerate(CAMS)}
        rng = np.random.default_rng(i)
        action = rng.normal(size=(steps, 14)).astype(np.float32)
        write_episode(path, Episode(views=views, qpos=action, action=action, instruction="transfer the cube",
                                    fps=fps))
    if missing:
        print(f"  {time.perf_counter() - start:.0f} s", flush=True)
    return paths


def robot_specs() -> dict:
    """The mixture's two other robots, as specs read from data would be."""
    from vidar.embodiment import CameraSpec, EmbodimentSpec

    arm = EmbodimentSpec("lerobot:so101_follower", "so101 follower", (
        CameraSpec("front", "a fixed front camera", False), CameraSpec("wrist", "a movable wrist camera", True)),
        tuple(f"joint_{i}" for i in range(5)) + ("gripper",), control_hz=30.0, source="bench")
    humanoid = EmbodimentSpec("lerobot:unitree_g1", "unitree g1", (CameraSpec("cam_high", "a fixed high camera", False),),
                              tuple(f"joint_{i}" for i in range(26)), control_hz=30.0, source="bench")
    return {"so101": arm, "g1": humanoid}


def write_robot_data(root: Path, spec, episodes: int, steps: int, fps: float) -> None:
    """Full-size episodes of another robot in `root` (made once), its spec recorded in each file."""
    from vidar.data.episode import Episode
    from vidar.data.hdf5 import read_episode_meta, write_episode

    root.mkdir(parents=True, exist_ok=True)
    for i in range(episodes):
        path = root / f"episode_{i:04d}.hdf5"
        if path.exists() and read_episode_meta(path)["num_steps"] == steps:
            continue
        views = {cam: frames(100 + i, c, steps) for c, cam in enumerate(spec.camera_names)}
        action = np.random.default_rng(i).normal(size=(steps, spec.action_dim)).astype(np.float32)
        write_episode(path, Episode(views=views, qpos=action, action=action, instruction="do the task", fps=fps,
                                    embodiment=spec.name, spec=spec))


def lerobot_copy(root: Path) -> Path:
    """The episodes of `root` as a LeRobot v3.0 dataset beside it (converted once with vidar convert, then reused)."""
    from vidar.data.convert import convert

    out = root.parent / f"{root.name}_lerobot"
    if not (out / "meta" / "info.json").is_file():
        start = time.perf_counter()
        convert(root, out)
        print(f"  converted to LeRobot v3.0 (AV1) in {time.perf_counter() - start:.0f} s: {out}", flush=True)
    return out


def disk_size(folder: Path) -> int:
    """Bytes of the files under `folder`."""
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


class MemorySampler(threading.Thread):
    """Peak summed RSS and PSS of this process and its children (the DataLoader workers), sampled."""

    def __init__(self, interval: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.interval, self.peak_rss, self.peak_pss, self.peak_worker_rss = interval, 0, 0, 0
        self.done = threading.Event()

    def run(self) -> None:
        import psutil

        me = psutil.Process()
        while not self.done.is_set():
            rss = pss = worker = 0
            for proc in [me, *me.children(recursive=True)]:
                try:
                    info = proc.memory_full_info()
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
                rss, pss = rss + info.rss, pss + getattr(info, "pss", info.rss)
                if proc.pid != me.pid:
                    worker = max(worker, info.rss)
            self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
            self.peak_worker_rss = max(self.peak_worker_rss, worker)
            self.done.wait(self.interval)


def run_way(args: argparse.Namespace) -> dict:
    """Load `args.batches` batches with `args.workers` workers and episode_cache_mb `args.cache_mb` (this process)."""
    import torch
    from torch.utils.data import DataLoader

    from vidar.data.clips import ClipDataset
    from vidar.data.formats import open_episodes

    if args.mixture:
        from torch.utils.data import ConcatDataset

        share = args.episodes // 3
        folders = [Path(args.root), *(Path(args.root).parent / f"{Path(args.root).name}_{name}" for name in robot_specs())]
        dataset = ConcatDataset([
            ClipDataset(open_episodes(folder)[:share], args.num_frames, args.clip_fps, AGG_H, AGG_W, samples_per_episode=4,
                        episode_cache_mb=args.cache_mb, signals=False) for folder in folders])
    else:
        episodes = open_episodes(args.root)[: args.episodes]
        dataset = ClipDataset(episodes, args.num_frames, args.clip_fps, AGG_H, AGG_W, samples_per_episode=4,
                              episode_cache_mb=args.cache_mb)
    sampler = MemorySampler()
    sampler.start()
    time.sleep(0.2)
    loader = DataLoader(dataset, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
                        generator=torch.Generator().manual_seed(0))
    start = time.perf_counter()
    first = None
    count = 0
    for batch in loader:
        count += 1
        if first is None:
            first = time.perf_counter()
        del batch
        if count == args.batches:
            break
    end = time.perf_counter()
    time.sleep(0.2)
    sampler.done.set()
    sampler.join()
    clips = (count - 1) * args.batch_size
    return {
        "first_batch_s": first - start,
        "clips_per_s": clips / (end - first) if end > first else float("nan"),
        "peak_rss": sampler.peak_rss, "peak_pss": sampler.peak_pss, "peak_worker_rss": sampler.peak_worker_rss,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--steps", type=int, default=50, help="steps per episode (stored at 10 Hz)")
    parser.add_argument("--batches", type=int, default=60, help="batches loaded per way")
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--num-frames", type=int, default=8, help="frames per clip")
    parser.add_argument("--clip-fps", type=float, default=10.0, help="clip rate")
    parser.add_argument("--stored-fps", type=float, default=STORED_FPS, help="rate the episodes are stored at")
    parser.add_argument("--ways", choices=["cache", "formats", "embodiments"], default="cache",
                        help="cache: per-clip reads vs cached episodes (HDF5); formats: ACT HDF5 vs LeRobot v3.0; "
                             "embodiments: ALOHA alone vs a mixture of three robots")
    parser.add_argument("--lru-mb", type=float, default=512, help="budget of the bounded-cache way (MB per worker)")
    parser.add_argument("--root", help="folder for the episodes (kept; default: a temporary one, deleted)")
    parser.add_argument("--keep", action="store_true", help="keep a temporary --root")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cache-mb", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--mixture", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_way(args)))
        return

    temporary = args.root is None
    root = Path(args.root or tempfile.mkdtemp(prefix="vidar_bench_loader_"))
    root.mkdir(parents=True, exist_ok=True)
    try:
        paths = write_data(root, args.episodes, args.steps, args.stored_fps)
        disk = sum(p.stat().st_size for p in paths)
        episode_mb = args.steps * AGG_H * AGG_W * 3 / 2**20
        whole_mb = math.ceil(args.episodes * episode_mb * 1.05) + 1  # more than every episode: nothing dropped
        print(f"{args.episodes} episodes x {args.steps} steps x 3 cameras {CAM_W}x{CAM_H}: {disk / 1e9:.2f} GB on "
              f"disk; {episode_mb:.0f} MB per aggregated {AGG_W}x{AGG_H} episode; {args.workers} workers, "
              f"{args.batches} batches of {args.batch_size} clips of {args.num_frames} frames at {args.clip_fps:g} fps "
              f"from {args.stored_fps:g} Hz, shuffled", flush=True)
        mixture = set()
        if args.ways == "embodiments":
            for name, spec in robot_specs().items():
                write_robot_data(root.parent / f"{root.name}_{name}", spec, args.episodes // 3, args.steps,
                                 args.stored_fps)
            ways = [("ALOHA alone, frames per clip", 0.0, root),
                    (f"3 robots ({args.episodes // 3} episodes each), frames per clip", 0.0, root)]
            mixture = {ways[1][0]}
        elif args.ways == "formats":
            ways = [("ACT HDF5 (gzip), frames per clip", 0.0, root), ("LeRobot v3.0 (AV1), frames per clip", 0.0,
                                                                      lerobot_copy(root))]
        else:
            ways = [("frames per clip (new default)", 0.0, root), (f"LRU {args.lru_mb:g} MB per worker", args.lru_mb, root),
                    ("whole episodes (old default)", float(whole_mb), root)]
        rows = []
        for name, cache_mb, folder in ways:
            command = [sys.executable, __file__, "--child", "--root", str(folder), "--episodes", str(args.episodes),
                       "--batches", str(args.batches), "--batch-size", str(args.batch_size),
                       "--workers", str(args.workers), "--num-frames", str(args.num_frames),
                       "--clip-fps", str(args.clip_fps), "--cache-mb", str(cache_mb),
                       *(["--mixture"] if name in mixture else [])]
            start, load = time.perf_counter(), os.getloadavg()[0]
            done = subprocess.run(command, capture_output=True, text=True, check=True)
            result = json.loads(done.stdout.strip().splitlines()[-1])
            result["load"] = (load, os.getloadavg()[0])  # other work on the machine slows every way alike
            print(f"  {name}: {time.perf_counter() - start:.0f} s", flush=True)
            rows.append((name, cache_mb, result))
        print(f"{os.cpu_count()} CPU cores; load average (1 min) before -> after each way")
        print()
        print("| reads | episode_cache_mb | clips/s | first batch (s) | peak RSS, sum (GB) | peak PSS, sum (GB) "
              "| peak RSS, largest worker (GB) | load |")
        print("|---|---|---|---|---|---|---|---|")
        for name, cache_mb, r in rows:
            if args.ways == "formats":
                name = f"{name} ({disk_size(root if 'HDF5' in name else lerobot_copy(root)) / 1e9:.2f} GB)"
            print(f"| {name} | {cache_mb:g} | {r['clips_per_s']:.2f} | {r['first_batch_s']:.1f} | "
                  f"{r['peak_rss'] / 1e9:.2f} | {r['peak_pss'] / 1e9:.2f} | {r['peak_worker_rss'] / 1e9:.2f} | "
                  f"{r['load'][0]:.1f} -> {r['load'][1]:.1f} |")
    finally:
        if temporary and not args.keep:
            for folder in (root, *(root.parent / f"{root.name}_{name}" for name in ("lerobot", *robot_specs()))):
                shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
