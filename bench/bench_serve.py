"""`vidar serve`'s costs: the round trip over the wire vs the same policy in process, and throughput.

1. Overhead: `RemotePolicy.act` against a server in another process minus `policy.act` in this one, on
   the same observations, alternated, at the simulator's camera size (120x160) and a real ALOHA's
   (480x640, whose unified frame is 640x720 at full scale). Two policies: `scripted` (acting costs
   nothing, so the difference is the wire alone) and the Vidar policy of the embedded default (tiny DiT,
   random init, K = 3, heuristic reranker, ResNet-18 IDM), whose planning time the overhead is set
   against (goal: at most 5 ms or 5% of planning, whichever is larger). Also the round trip minus the
   server's own act time (the reply's `server_timing.infer_ms`): the wire alone, free of the policy's
   run-to-run noise.
2. Throughput of the Vidar policy with 1, 4 and 8 clients at once, without (max_batch 1) and with
   (max_batch 8) batching of concurrent requests into one sampling call.

3. With `--hostile`: the round-trip latency of a client of the `scripted` policy (at 120x160) quiet, and while
   another client sends a worst-case message again and again: 16 MB of nested empty maps (a map bomb,
   refused), or the largest message accepted (three 1300x1300 images, 15.2 MB, decoded and checked).

Run: python bench/bench_serve.py [--repeats 15 --requests 6 --steps 10] [--hostile --requests 200]
(the server runs as `python bench/bench_serve.py --child ...`, a process of its own, as on a GPU box)
"""

from __future__ import annotations

import os

# Client and server share this machine's cores here (on a robot they do not): idle OpenMP threads of one process
# must not spin-wait on the cores the other is computing on. Set before torch loads; the server inherits it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import statistics  # noqa: E402
import subprocess
import sys
import threading
import time

import numpy as np  # noqa: E402
import torch  # noqa: E402

from vidar.embodiment import ALOHA, get_embodiment  # noqa: E402
from vidar.policies import EpisodeContext, build_policy  # noqa: E402
from vidar.policies.remote import RemotePolicy  # noqa: E402
from vidar.sim.env import Observation  # noqa: E402

SIZES = {"sim 120x160": (120, 160), "ALOHA 480x640": (480, 640)}


def vidar_policy(steps: int):
    """The embedded default's Vidar policy shape with random weights (seeded: the same in every process)."""
    from vidar.backbones.tiny_dit import TinyDiT
    from vidar.idm.resnet import ResNetIDM
    from vidar.policies.frames import FrameDecoder
    from vidar.policies.vidar import VidarPolicy
    from vidar.rerank.heuristic import HeuristicReranker
    from vidar.video.pipeline import VideoPipeline

    torch.manual_seed(0)
    pipeline = VideoPipeline(TinyDiT().eval(), steps=steps, guidance_scale=2.0, shift=3.0, sampler="unipc")
    idm = ResNetIDM(depth=18).eval()
    idm.normalizer.fit(torch.randn(64, 14))
    return VidarPolicy(pipeline, FrameDecoder(idm), HeuristicReranker(), 72, 64, 8, 10.0, candidates=3,
                       mode="receding_horizon")


def make_policy(name: str, steps: int):
    return vidar_policy(steps) if name == "vidar" else build_policy({"name": "scripted", "chunk": 50})


def child(args: argparse.Namespace) -> None:
    """Serve one policy on a free loopback port and print its URL."""
    from vidar.serve.messages import RequestReader
    from vidar.serve.server import PolicyServer

    reader = RequestReader(get_embodiment("aloha"), default_episode=EpisodeContext("transfer_cube", 0))
    server = PolicyServer(make_policy(args.policy, args.steps), reader, port=0, max_batch=args.max_batch,
                          policy_name=args.policy)
    server.serve_forever(ready=lambda url: print(url, flush=True))


class Served:
    """A server process for one policy and batch size."""

    def __init__(self, policy: str, steps: int, max_batch: int = 1) -> None:
        self.process = subprocess.Popen(
            [sys.executable, __file__, "--child", "--policy", policy, "--steps", str(steps), "--max-batch",
             str(max_batch)], stdout=subprocess.PIPE, text=True)
        self.url = self.process.stdout.readline().strip()
        if not self.url.startswith("ws://"):
            raise RuntimeError(f"the server did not start (printed {self.url!r})")

    def __enter__(self) -> str:
        return self.url

    def __exit__(self, *exc: object) -> None:
        self.process.terminate()
        self.process.wait(30)


def observation(size: tuple[int, int], seed: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    images = {name: rng.integers(0, 255, (*size, 3), dtype=np.uint8) for name in ALOHA.camera_names}
    return Observation(qpos=np.zeros(14, np.float32), qvel=np.zeros(14, np.float32), images=images)


def overhead(policy_name: str, size: tuple[int, int], repeats: int,
             steps: int) -> tuple[float, float, float, float]:
    """Medians (seconds) of: in-process act, remote act, their paired difference, remote act minus the server's act."""
    local = make_policy(policy_name, steps)
    obs = observation(size)
    with Served(policy_name, steps) as url:
        remote = RemotePolicy(url, timeout_s=600)
        for policy in (local, remote):
            policy.reset(EpisodeContext("transfer_cube", 0))
            policy.act(obs, "transfer the cube")  # warm-up
        pairs = []
        for _ in range(repeats):
            times = []
            for policy in (local, remote):
                start = time.perf_counter()
                policy.act(obs, "transfer the cube")
                times.append(time.perf_counter() - start)
            pairs.append(times)
        remote.close()
    wire = [c["round_trip_ms"] / 1000 - c["server_timing"]["infer_ms"] / 1000 for c in remote.chunks[-repeats:]]
    locals_, remotes = [p[0] for p in pairs], [p[1] for p in pairs]
    return (statistics.median(locals_), statistics.median(remotes), statistics.median(r - a for a, r in pairs),
            statistics.median(wire))


def throughput(clients: int, max_batch: int, requests: int, steps: int) -> tuple[float, float]:
    """Requests per second and the median latency of `clients` robots sending `requests` each at once."""
    with Served("vidar", steps, max_batch) as url:
        robots = [RemotePolicy(url, timeout_s=600) for _ in range(clients)]
        for k, robot in enumerate(robots):
            robot.reset(EpisodeContext("transfer_cube", k))
            robot.act(observation((120, 160), k), "transfer the cube")  # warm-up and episode start
        latencies: list[float] = []
        barrier = threading.Barrier(clients + 1)

        def run(robot: RemotePolicy, k: int) -> None:
            obs = observation((120, 160), k)
            barrier.wait()
            for _ in range(requests):
                start = time.perf_counter()
                robot.act(obs, "transfer the cube")
                latencies.append(time.perf_counter() - start)

        threads = [threading.Thread(target=run, args=(robot, k)) for k, robot in enumerate(robots)]
        for thread in threads:
            thread.start()
        barrier.wait()
        start = time.perf_counter()
        for thread in threads:
            thread.join()
        wall = time.perf_counter() - start
        for robot in robots:
            robot.close()
    return clients * requests / wall, statistics.median(latencies)


def map_bomb() -> bytes:
    """16 MB of msgpack: 4096 arrays of 4096 empty maps (one byte each)."""
    return b"\xdc" + (4096).to_bytes(2, "big") + (b"\xdc" + (4096).to_bytes(2, "big") + b"\x80" * 4096) * 4096


def largest_accepted() -> bytes:
    """A request just under the server's 16 MiB limit: three 1300x1300 RGB images, a state and a prompt."""
    from vidar import wire

    image = np.random.default_rng(0).integers(0, 255, (1300, 1300, 3), dtype=np.uint8)
    return wire.pack({"images": {c: image for c in ("cam_high", "cam_left_wrist", "cam_right_wrist")},
                      "state": np.zeros(14, np.float32), "prompt": "transfer the cube"})


def hostile(requests: int) -> None:
    """Median and 90th-percentile latency of a quiet client alone and beside a hostile one, as a markdown table."""
    def latencies(url: str) -> list[float]:
        robot = RemotePolicy(url, timeout_s=600)
        robot.reset(EpisodeContext("transfer_cube", 0))
        obs = observation((120, 160))
        robot.act(obs, "transfer the cube")
        out = []
        for _ in range(requests):
            start = time.perf_counter()
            robot.act(obs, "transfer the cube")
            out.append(time.perf_counter() - start)
        robot.close()
        return out

    rows = []
    with Served("scripted", 1) as url:
        rows.append(("none (quiet)", latencies(url), 0))
        for name, kind in (("map bomb, 16 MB", "bomb"), ("largest accepted, 15.2 MB", "largest")):
            attacker = subprocess.Popen([sys.executable, __file__, "--attack", kind, "--url", url],
                                        stdout=subprocess.PIPE, text=True)  # its own process: no shared GIL
            assert attacker.stdout.readline().strip() == "attacking"
            time.sleep(1.0)
            measured = latencies(url)
            attacker.terminate()
            sent = int(attacker.communicate(timeout=60)[0].strip() or 0)
            rows.append((name, measured, sent))
    quiet = statistics.median(rows[0][1])
    print("\n| other client sends | messages it sent | median latency ms | p90 latency ms | median / quiet |")
    print("|---|---|---|---|---|")
    for name, values, sent in rows:
        values = sorted(values)
        p90 = values[int(0.9 * (len(values) - 1))]
        print(f"| {name} | {sent} | {statistics.median(values) * 1000:.2f} | {p90 * 1000:.2f} | "
              f"{statistics.median(values) / quiet:.2f}x |", flush=True)


def attack(kind: str, url: str) -> None:
    """Send one worst-case message after another until terminated; print how many were answered."""
    import signal

    from websockets.sync.client import connect

    message = map_bomb() if kind == "bomb" else largest_accepted()
    sent = 0

    def stop(*_: object) -> None:
        print(sent, flush=True)
        sys.exit(0)

    signal.signal(signal.SIGTERM, stop)
    with connect(url, max_size=None, open_timeout=30) as ws:
        ws.recv(timeout=30)
        print("attacking", flush=True)
        while True:
            ws.send(message)
            ws.recv(timeout=60)
            sent += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--requests", type=int, default=6)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--policy", default="vidar", help=argparse.SUPPRESS)
    parser.add_argument("--max-batch", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--hostile", action="store_true", help="only the latency beside a hostile client")
    parser.add_argument("--attack", choices=["bomb", "largest"], help=argparse.SUPPRESS)
    parser.add_argument("--url", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    if args.attack:
        attack(args.attack, args.url)
        return
    if args.hostile:
        hostile(args.requests)
        return
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; vidar policy: tiny DiT random init, "
          f"72x64 unified frame, 8 frames, {args.steps} UniPC steps, K=3, heuristic, ResNet-18 IDM")
    print("\n| policy | cameras | in process ms | through the server ms | paired difference ms | "
          "round trip - server's act ms | overhead / planning |")
    print("|---|---|---|---|---|---|---|")
    for policy in ("scripted", "vidar"):
        for label, size in SIZES.items():
            local, remote, extra, wire = overhead(policy, size, args.repeats, args.steps)
            share = f"{wire / local:.1%}" if policy == "vidar" else "-"
            print(f"| {policy} | {label} | {local * 1000:.2f} | {remote * 1000:.2f} | {extra * 1000:.2f} | "
                  f"{wire * 1000:.2f} | {share} |", flush=True)
    print("\n| clients | max_batch | requests/s | median latency s |")
    print("|---|---|---|---|")
    for clients in (1, 4, 8):
        for max_batch in (1, 8):
            rate, latency = throughput(clients, max_batch, args.requests, args.steps)
            print(f"| {clients} | {max_batch} | {rate:.2f} | {latency:.2f} |", flush=True)


if __name__ == "__main__":
    main()
