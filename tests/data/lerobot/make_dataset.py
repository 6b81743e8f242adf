"""Write a small ALOHA-like reference dataset with LeRobot's own API.

usage: python make_dataset.py OUT_ROOT [--small-files]
Works with lerobot 0.4.4 (codebase v3.0) and lerobot 0.3.3 (codebase v2.1).
"""
import inspect
import json
import logging
import shutil
import sys
import time
from pathlib import Path

import numpy as np

logging.basicConfig(level=logging.INFO)

from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset

JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"]
NAMES = [f"left_{j}" for j in JOINTS] + [f"right_{j}" for j in JOINTS]
CAMS = ["cam_high", "cam_left_wrist", "cam_right_wrist"]
H, W = 48, 64
LENGTHS = [20, 13, 27]
TASKS = ["pick the cube", "insert the peg", "pick the cube"]
FPS = 50


def state(ep, t):
    return (ep * 100 + t + np.arange(14) / 100).astype(np.float32)


def frame_img(ep, t, h=H, w=W):
    y, x, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    return ((40 * ep + 3 * t + x + 2 * y + 60 * c) % 256).astype(np.uint8)


def features(h=H, w=W):
    f = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": NAMES},
        "action": {"dtype": "float32", "shape": (14,), "names": NAMES},
    }
    for cam in CAMS:
        f[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
    return f


def main():
    out = Path(sys.argv[1])
    small = "--small-files" in sys.argv
    if out.exists():
        shutil.rmtree(out)
    print("CODEBASE_VERSION", CODEBASE_VERSION)
    kwargs = dict(repo_id=f"vidar/{out.name}", root=out, fps=FPS, robot_type="aloha",
                  features=features(), use_videos=True)
    create_params = inspect.signature(LeRobotDataset.create).parameters
    if small and "metadata_buffer_size" in create_params:
        kwargs["metadata_buffer_size"] = 1
    ds = LeRobotDataset.create(**kwargs)
    if small:
        # LeRobotDataset.create (0.4.4) does not take chunk settings; the metadata object does.
        if hasattr(ds.meta, "update_chunk_settings"):
            import os
            cs = int(os.environ.get("CHUNKS_SIZE", 2))
            dmb = float(os.environ.get("DATA_MB", 0.001))
            vmb = float(os.environ.get("VIDEO_MB", 0.001))
            ds.meta.update_chunk_settings(chunks_size=cs, data_files_size_in_mb=dmb, video_files_size_in_mb=vmb)
            print("chunk settings:", ds.meta.get_chunk_settings())
        else:  # v2.1 (0.3.x): one file per episode; only chunks_size matters, set it in info.json
            from lerobot.datasets.utils import write_info
            ds.meta.info["chunks_size"] = 2
            write_info(ds.meta.info, ds.meta.root)
            print("chunks_size set to", ds.meta.chunks_size)
    add_params = inspect.signature(ds.add_frame).parameters
    timings = []
    for ep, (n, task) in enumerate(zip(LENGTHS, TASKS)):
        for t in range(n):
            fr = {"observation.state": state(ep, t), "action": state(ep, t) + np.float32(0.5)}
            for cam in CAMS:
                fr[f"observation.images.{cam}"] = frame_img(ep, t)
            if "task" in add_params:  # 0.3.x: add_frame(frame, task, timestamp=None)
                ds.add_frame(fr, task=task)
            else:  # 0.4.x: task inside the frame dict
                fr["task"] = task
                ds.add_frame(fr)
        t0 = time.perf_counter()
        ds.save_episode()
        timings.append(time.perf_counter() - t0)
        print(f"episode {ep}: save_episode (incl. video encoding of 3 cams) took {timings[-1]:.2f}s")
    if hasattr(ds, "finalize"):
        t0 = time.perf_counter()
        ds.finalize()
        print(f"finalize took {time.perf_counter()-t0:.3f}s")
    else:
        print("no finalize() in this version")
    (out.parent / f"{out.name}.timings.json").write_text(json.dumps({"save_episode_s": timings}))


if __name__ == "__main__":
    main()
