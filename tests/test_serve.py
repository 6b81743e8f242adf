"""`vidar serve`: openpi's wire protocol through real sockets on 127.0.0.1 (bounded in count and time)."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from vidar.embodiment import get_embodiment
from vidar.errors import ConfigError
from vidar.policies import EpisodeContext, build_policy
from vidar.policies.base import act_batch, fork
from vidar.policies.remote import RemoteError, RemotePolicy
from vidar import wire
from vidar.serve.messages import RequestReader
from vidar.serve.server import BackgroundServer, ByteBudget, PolicyServer
from vidar.sim.evaluate import evaluate_policy
from vidar.sim.experts import expert_joint_trajectory

CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")
TIMEOUT = 20  # seconds any one receive may wait


class EchoPolicy:
    """Replies with its observed state, `chunk` times, plus 1000 x the batch it was acted on in (swaps show)."""

    batches: list[int] = []  # class-wide: the server acts on copies (one per connection)
    seen: list[dict] = []

    def __init__(self, chunk: int = 5, delay: float = 0.0) -> None:
        self.chunk, self.delay = chunk, delay

    def reset(self, context: EpisodeContext) -> None:
        self.context = context

    def act(self, observation, instruction):
        return self.act_batch([self], [observation], [instruction])[0]

    @classmethod
    def act_batch(cls, policies, observations, instructions):
        cls.batches.append(len(policies))
        time.sleep(policies[0].delay)
        out = []
        for policy, observation in zip(policies, observations):
            cls.seen.append({name: image.shape for name, image in observation.images.items()})
            out.append(np.repeat(np.asarray(observation.qpos, np.float64)[None], policy.chunk, axis=0))
        return out


def observation(value: float = 0.0, size: tuple[int, int] = (24, 32), layout: str = "hwc") -> dict:
    shape = (*size, 3) if layout == "hwc" else (3, *size)
    return {"images": {name: np.full(shape, 100, np.uint8) for name in CAMERAS},
            "state": np.full(14, value, np.float32), "prompt": "transfer the cube"}


def reader(**kwargs) -> RequestReader:
    return RequestReader(get_embodiment("aloha"), default_episode=EpisodeContext("transfer_cube", 3), **kwargs)


@contextlib.contextmanager
def served(policy, **kwargs):
    kwargs.setdefault("port", 0)
    server = PolicyServer(policy, kwargs.pop("reader", None) or reader(), policy_name=type(policy).__name__, **kwargs)
    with BackgroundServer(server) as url:
        yield url, server


def counted(server: PolicyServer, **expected: int) -> bool:
    """Whether the server's counters reach `expected` within TIMEOUT. A client has its reply a moment before the
    server counts it (the count follows the send), so a test polls rather than reading the counters once."""
    deadline = time.perf_counter() + TIMEOUT
    while any(server.stats[k] != v for k, v in expected.items()) and time.perf_counter() < deadline:
        time.sleep(0.02)
    return all(server.stats[k] == v for k, v in expected.items())


def raw_exchange(ws, payload: bytes | str):
    ws.send(payload)
    reply = ws.recv(timeout=TIMEOUT)
    return reply if isinstance(reply, str) else wire.unpack(reply)


# --- the wire ----------------------------------------------------------------------------------


def test_arrays_travel_both_ways_between_vidar_and_openpi_encodings():
    arrays = {"u8": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "f32": np.linspace(0, 1, 14, dtype=np.float32),
              "i64": np.array([-3, 7]), "b": np.array([True, False]), "scalar": np.float32(2.5)}
    ours = wire.unpack(msgpack_numpy.packb(arrays))
    theirs = msgpack_numpy.unpackb(wire.pack(arrays))
    for decoded in (ours, theirs):
        for key, value in arrays.items():
            assert np.asarray(decoded[key]).dtype == np.asarray(value).dtype
            np.testing.assert_array_equal(decoded[key], value)


@pytest.mark.parametrize("payload, phrase", [
    ({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "refused array dtype"),
    ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": [1000, 1000]}, "needs 4000000 bytes"),
    ({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4", b"shape": [-1]}, "non-negative"),
    ({b"__ndarray__": True, b"data": b"\0", b"dtype": "not-a-dtype", b"shape": [1]}, "dtype"),
])
def test_object_arrays_and_inconsistent_arrays_are_refused(payload, phrase):
    with pytest.raises(wire.WireError, match=phrase):
        wire.unpack(msgpack.packb({"state": payload}))
    with pytest.raises(wire.WireError, match="only bool, int, uint and float"):
        wire.pack({"x": np.array([object()], dtype=object)})


# --- openpi-client against the server ----------------------------------------------------------


def test_openpi_client_gets_the_scripted_experts_actions_and_the_metadata():
    policy = build_policy({"name": "scripted", "chunk": 50})
    with served(policy) as (url, _):
        client = WebsocketClientPolicy(url)
        metadata = client.get_server_metadata()
        assert metadata["action_dim"] == 14 and metadata["action_horizon"] == 50 and metadata["control_hz"] == 50
        assert metadata["cameras"] == list(CAMERAS)
        first, second = client.infer(observation()), client.infer(observation(size=(480, 640)))
    expert = expert_joint_trajectory("transfer_cube", 3)  # the default episode: serve.task, serve.seed
    assert first["actions"].shape == (50, 14)
    np.testing.assert_allclose(np.concatenate([first["actions"], second["actions"]]), expert[:100], atol=0)
    assert {"infer_ms", "queue_ms", "total_ms"} <= set(first["server_timing"]) and "prev_total_ms" in second["server_timing"]


@pytest.fixture(scope="module")
def tiny_vidar(tiny_run):
    return build_policy({"name": "vidar", "run": str(tiny_run), "candidates": 2, "steps": 2, "num_frames": 5,
                         "device": "cpu", "reranker": {"name": "heuristic"}})


def test_openpi_client_gets_a_tiny_vidar_policys_chunk_with_its_chosen_candidate(tiny_vidar):
    policy = tiny_vidar
    with served(policy) as (url, _):
        client = WebsocketClientPolicy(url)
        metadata = client.get_server_metadata()
        reply = client.infer(observation(size=(480, 640), layout="chw"))  # a real ALOHA's frames, CHW
    assert reply["actions"].shape == (metadata["action_horizon"], 14) and np.isfinite(reply["actions"]).all()
    assert reply["chosen"] in (0, 1) and len(reply["scores"]) == 2 and reply["score"] == reply["scores"][reply["chosen"]]
    assert {"generation_ms", "rerank_ms", "decode_ms", "total_ms"} <= set(reply["server_timing"])
    assert metadata["image_size"] == list(policy.camera_size)


def test_concurrent_vidar_requests_sample_in_one_call_and_get_the_actions_they_get_alone(tiny_vidar):
    rng = np.random.default_rng(0)
    observations = [_sim_observation(0.0, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)) for _ in range(2)]
    calls, pipeline = [], tiny_vidar.pipeline

    class Counting:  # the same pipeline, counting its calls and their batch sizes
        backbone = pipeline.backbone

        def __call__(self, first_frames, *args):
            calls.append(len(first_frames))
            return pipeline(first_frames, *args)

    tiny_vidar.pipeline = Counting()
    try:
        copies = [fork(tiny_vidar) for _ in range(4)]
        for k, policy in enumerate(copies):
            policy.reset(EpisodeContext("transfer_cube", k % 2))
        together = act_batch(copies[:2], observations, ["transfer the cube"] * 2)
        alone = [policy.act(o, "transfer the cube") for policy, o in zip(copies[2:], observations)]
    finally:
        tiny_vidar.pipeline = pipeline
    assert calls == [2, 1, 1]
    for a, b in zip(together, alone):
        np.testing.assert_allclose(a, b, atol=1e-4)
    assert [p.chunk_info()["chosen"] for p in copies[:2]] == [p.chunk_info()["chosen"] for p in copies[2:]]
    copies[0].act(observations[0], "transfer the cube")  # a served copy keeps only its last plan
    assert [c["chunk"] for c in copies[0].chunks] == [1] and len(copies[0].imagined_frames()) == 0


def test_a_request_failing_in_a_batch_of_four_fails_alone_and_nothing_is_planned_twice(tiny_vidar):
    rng = np.random.default_rng(1)
    observations = [_sim_observation(0.0, rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)) for _ in range(4)]
    instructions = ["transfer the cube", "transfer the cube", "poison", "transfer the cube"]
    calls, pipeline, reranker = [], tiny_vidar.pipeline, tiny_vidar.reranker

    class Counting:
        backbone = pipeline.backbone

        def __call__(self, first_frames, *args):
            calls.append(len(first_frames))
            return pipeline(first_frames, *args)

    class Poisoned:  # fails on one stream's candidates only
        def rank(self, candidates):
            if candidates.instruction == "poison":
                raise ValueError("cannot rank this one")
            return reranker.rank(candidates)

    tiny_vidar.pipeline, tiny_vidar.reranker = Counting(), Poisoned()
    try:
        copies = [fork(tiny_vidar) for _ in range(7)]
        for k, policy in enumerate(copies):
            policy.reset(EpisodeContext("transfer_cube", k % 4 if k < 4 else [0, 1, 3][k - 4]))
        together = act_batch(copies[:4], observations, instructions)
        alone = [copies[4 + j].act(observations[i], instructions[i]) for j, i in enumerate([0, 1, 3])]
    finally:
        tiny_vidar.pipeline, tiny_vidar.reranker = pipeline, reranker
    assert calls == [4, 1, 1, 1]  # the batch sampled once, nothing re-run after the failure
    assert isinstance(together[2], ValueError) and "cannot rank" in str(together[2])
    for a, b in zip([together[i] for i in (0, 1, 3)], alone):
        np.testing.assert_allclose(a, b, atol=1e-4)
    assert [p.planned for p in copies[:4]] == [1, 1, 0, 1]


def test_a_failing_request_in_a_served_batch_gets_its_error_and_the_others_their_chunks():
    class Picky(EchoPolicy):
        @classmethod
        def act_batch(cls, policies, observations, instructions):
            if len(policies) == 1:  # the first request holds the worker while the next four queue up
                time.sleep(1.0)
            chunks = super().act_batch(policies, observations, instructions)
            return [ValueError("negative joints") if o.qpos[0] < 0 else c for o, c in zip(observations, chunks)]

    EchoPolicy.batches = []
    replies: dict[int, object] = {}
    with served(Picky(), max_batch=4) as (url, server):
        def robot(k: int, delay: float) -> None:
            client = WebsocketClientPolicy(url)
            time.sleep(delay)
            try:
                replies[k] = client.infer(observation(-1.0 if k == 3 else float(k)))["actions"]
            except RuntimeError as error:
                replies[k] = error

        threads = [threading.Thread(target=robot, args=(k, 0.0 if k == 0 else 0.4)) for k in range(5)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        assert counted(server, answered=4, errors=1), server.stats
    assert EchoPolicy.batches == [1, 4]  # acted on once each: the failure re-ran nothing
    assert "policy error: ValueError: negative joints" in str(replies[3])
    assert all(np.all(replies[k] == float(k)) for k in (0, 1, 2, 4))


def test_frames_of_another_size_or_layout_are_resized_to_the_cameras_size():
    for size, expected in [((48, 64), (48, 64, 3)), (None, (480, 640, 3))]:
        EchoPolicy.seen = []
        with served(EchoPolicy(), reader=reader(camera_size=size)) as (url, _):
            client = WebsocketClientPolicy(url)
            client.infer(observation(size=(480, 640), layout="chw"))
            client.infer(observation(size=(480, 640)))
        views = {"top", "left_wrist", "right_wrist"}
        assert EchoPolicy.seen == [dict.fromkeys(views, expected)] * 2, size


# --- bad messages ------------------------------------------------------------------------------


def _bad(**change):
    message = observation()
    for key, value in change.items():
        if value is None:
            message.pop(key)
        else:
            message[key] = value
    return wire.pack(message)


BAD_MESSAGES = {
    "garbage bytes": (b"\xc1\xff\x00garbage", "not a valid msgpack"),
    "a text frame": ("hello", "text frame"),
    "not a map": (wire.pack([1, 2, 3]), "must be a map"),
    "missing images": (_bad(images=None), "missing key `images`"),
    "missing state": (_bad(state=None), "missing key `state`"),
    "missing prompt": (_bad(prompt=None), "missing key `prompt`"),
    "state of the wrong shape": (_bad(state=np.zeros(7, np.float32)), "shape [14]"),
    "state of the wrong dtype": (_bad(state=["a"] * 14), "must be a numeric array"),
    "NaN in the state": (_bad(state=np.r_[np.zeros(13), np.nan].astype(np.float32)), "NaN or inf at index 13"),
    "an image with 4 channels": (_bad(images={n: np.zeros((24, 32, 4), np.uint8) for n in CAMERAS}), "3 (RGB) channels"),
    "an image with no channels": (_bad(images={n: np.zeros((24, 32), np.uint8) for n in CAMERAS}), "no channel axis"),
    "a float image": (_bad(images={n: np.zeros((24, 32, 3), np.float32) for n in CAMERAS}), "must be uint8"),
    "a missing camera": (_bad(images={"cam_high": np.zeros((24, 32, 3), np.uint8)}), "no camera `cam_left_wrist`"),
    "an object array": (msgpack.packb({"state": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O",
                                                 b"shape": [1]}}), "refused array dtype"),
    "over the size limit": (_bad(images={n: np.zeros((300, 400, 3), np.uint8) for n in CAMERAS}), "over the server's limit"),
}


def test_every_bad_message_gets_an_error_and_the_connection_and_server_keep_working():
    with served(EchoPolicy(), max_message_bytes=2**20) as (url, server):
        with connect(url, open_timeout=TIMEOUT) as ws:
            wire.unpack(ws.recv(timeout=TIMEOUT))
            for name, (payload, phrase) in BAD_MESSAGES.items():
                reply = raw_exchange(ws, payload)
                assert isinstance(reply, str) and phrase in reply, (name, reply)
                good = raw_exchange(ws, wire.pack(observation(len(name))))
                assert not isinstance(good, str) and np.all(good["actions"] == len(name)), name
        client = WebsocketClientPolicy(url)  # a new connection works too
        with pytest.raises(RuntimeError, match="missing key `state`"):
            client.infer({"images": observation()["images"], "prompt": "x"})
        assert np.all(client.infer(observation(7.0))["actions"] == 7.0)
        assert server.stats["errors"] == len(BAD_MESSAGES) + 1


def test_a_policy_that_fails_gets_an_error_reply_and_the_next_request_is_answered():
    class Flaky(EchoPolicy):
        def act(self, observation, instruction):
            if observation.qpos[0] < 0:
                raise ValueError("cannot act on negative joints")
            return super().act(observation, instruction)

    with served(Flaky()) as (url, _):
        client = WebsocketClientPolicy(url)
        with pytest.raises(RuntimeError, match="policy error: ValueError: cannot act on negative joints"):
            client.infer(observation(-1.0))
        assert np.all(client.infer(observation(2.0))["actions"] == 2.0)


# --- many robots at once -----------------------------------------------------------------------


@pytest.mark.parametrize("max_batch", [1, 4])
def test_eight_clients_times_twenty_requests_are_all_answered_none_swapped(max_batch):
    EchoPolicy.batches = []
    clients, requests, failures = 8, 20, []
    with served(EchoPolicy(chunk=3, delay=0.002), max_batch=max_batch) as (url, server):
        def robot(k: int) -> None:
            try:
                client = WebsocketClientPolicy(url)
                for i in range(requests):
                    value = 100.0 * k + i
                    reply = client.infer(observation(value))
                    if reply["actions"].shape != (3, 14) or not np.all(reply["actions"] == value):
                        failures.append((k, i, reply["actions"][0, 0]))
            except Exception as error:  # noqa: BLE001 - reported below
                failures.append((k, repr(error)))

        threads = [threading.Thread(target=robot, args=(k,)) for k in range(clients)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        assert not failures and counted(server, answered=clients * requests), server.stats
        assert json.loads(urllib.request.urlopen(url.replace("ws", "http", 1) + "/healthz", timeout=TIMEOUT).read())[
            "status"] == "ok"
    assert sum(EchoPolicy.batches) == clients * requests
    assert max(EchoPolicy.batches) <= max_batch and (max_batch == 1 or max(EchoPolicy.batches) > 1)


def test_a_client_that_leaves_mid_request_frees_its_slot_and_a_late_reply_never_answers_the_next_request():
    with served(EchoPolicy(delay=0.5)) as (url, server):
        with connect(url, open_timeout=TIMEOUT) as ws:  # leaves while its request is being answered
            ws.recv(timeout=TIMEOUT)
            ws.send(wire.pack(observation(1.0)))
        remote = RemotePolicy(url, timeout_s=0.2)
        remote.reset(EpisodeContext("transfer_cube", 0))
        with pytest.raises(RemoteError, match="did not answer within 0.2 s"):
            remote.act(_sim_observation(2.0), "x")
        remote.timeout_s = TIMEOUT
        remote.reset(EpisodeContext("transfer_cube", 1))
        assert np.all(remote.act(_sim_observation(3.0), "x") == 3.0)  # not the late reply to 2.0
        health = json.loads(urllib.request.urlopen(url.replace("ws", "http", 1) + "/healthz", timeout=TIMEOUT).read())
        assert health["status"] == "ok" and health["clients"] == 1
    assert server.stats["dropped"] >= 1


def test_healthz_answers_while_the_policy_is_busy():
    class Busy(EchoPolicy):  # acts only once the test lets it
        acting, release = threading.Event(), threading.Event()
        released: list[bool] = []

        @classmethod
        def act_batch(cls, policies, observations, instructions):
            cls.acting.set()
            cls.released.append(cls.release.wait(TIMEOUT))
            return super().act_batch(policies, observations, instructions)

    with served(Busy()) as (url, _):
        with connect(url, open_timeout=TIMEOUT) as ws:
            ws.recv(timeout=TIMEOUT)
            ws.send(wire.pack(observation(1.0)))
            assert Busy.acting.wait(TIMEOUT)
            health = json.loads(urllib.request.urlopen(url.replace("ws", "http", 1) + "/healthz",
                                                       timeout=TIMEOUT).read())
            assert health["queued"] == 0 and health["clients"] == 1
            Busy.release.set()
            assert np.all(wire.unpack(ws.recv(timeout=TIMEOUT))["actions"] == 1.0)
    assert Busy.released == [True]  # /healthz was answered while the policy was still acting


# --- the API key -------------------------------------------------------------------------------


def test_a_wrong_or_missing_api_key_is_refused_with_a_reason_and_the_key_never_logged(caplog):
    key = "s3cret-key-for-the-test"
    caplog.set_level(logging.DEBUG)
    with served(EchoPolicy(), api_key=key) as (url, server):
        for given in (None, "wrong-key"):  # refused before the websocket upgrade: 401, no 101 first
            with pytest.raises(InvalidStatus) as refused:
                WebsocketClientPolicy(url, api_key=given)
            assert refused.value.response.status_code == 401
            assert b"missing or wrong API key" in refused.value.response.body
        assert _status_with_headers(server.port, [("Authorization", f"Api-Key {key}")] * 2) == 401  # two: refused
        assert np.all(WebsocketClientPolicy(url, api_key=key).infer(observation(4.0))["actions"] == 4.0)
        assert server.stats["refused"] == 3
        health = url.replace("ws", "http", 1) + "/healthz"
        assert json.loads(urllib.request.urlopen(health, timeout=TIMEOUT).read()) == {"status": "ok"}  # no key: no detail
        keyed = urllib.request.Request(health, headers={"Authorization": f"Api-Key {key}"})
        assert json.loads(urllib.request.urlopen(keyed, timeout=TIMEOUT).read())["policy"] == "EchoPolicy"
    assert key not in caplog.text
    with pytest.raises(ConfigError, match="needs an API key"):
        PolicyServer(EchoPolicy(), reader(), host="0.0.0.0")  # refused before anything binds


def _status_with_headers(port: int, headers: list[tuple[str, str]]) -> int:
    """The HTTP status the server answers a plain GET / carrying `headers` (repeated names allowed) with."""
    import http.client

    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
    connection.putrequest("GET", "/")
    for name, value in headers:
        connection.putheader(name, value)
    connection.endheaders()
    status = connection.getresponse().status
    connection.close()
    return status


def _sim_observation(value: float, image: np.ndarray | None = None):
    from vidar.sim.env import Observation

    image = np.zeros((24, 32, 3), np.uint8) if image is None else image
    return Observation(qpos=np.full(14, value, np.float32), qvel=np.zeros(14, np.float32),
                       images={name: image for name in ("top", "left_wrist", "right_wrist")})


# --- eval policy=remote ------------------------------------------------------------------------


class Recording:
    """Wraps a policy and keeps every chunk it returned."""

    def __init__(self, policy) -> None:
        self.policy, self.chunks = policy, []

    def reset(self, context):
        self.policy.reset(context)

    def act(self, observation, instruction):
        self.chunks.append(np.asarray(self.policy.act(observation, instruction)))
        return self.chunks[-1]


def test_eval_of_a_remote_scripted_policy_matches_in_process_action_for_action():
    kwargs = {"episodes": 2, "max_steps": 120, "camera_height": 24, "camera_width": 32, "progress": False}
    local = Recording(build_policy({"name": "scripted", "chunk": 40}))
    local_results = evaluate_policy(local, "transfer_cube", **kwargs)
    with served(build_policy({"name": "scripted", "chunk": 40})) as (url, _):
        remote = Recording(RemotePolicy(url, timeout_s=TIMEOUT))
        remote_results = evaluate_policy(remote, "transfer_cube", **kwargs)
    assert len(local.chunks) == len(remote.chunks) == 6
    for ours, theirs in zip(local.chunks, remote.chunks):
        np.testing.assert_array_equal(ours, theirs)
    assert local_results["max_rewards"] == remote_results["max_rewards"]


def test_serve_and_eval_policy_remote_through_the_cli(run_cli, tmp_path, cache_dir):
    key = "cli-secret-0123"
    env = {**os.environ, "VIDAR_CACHE": str(cache_dir), "VIDAR_API_KEY": key}
    server = subprocess.Popen([sys.executable, "-m", "vidar", "serve", "port=0", "max_requests=4", "policy.chunk=100",
                               f"hydra.run.dir={tmp_path / 'serve'}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, env=env)
    try:
        lines = []
        for line in server.stdout:
            lines.append(line)
            if "vidar serve: policy scripted on ws://" in line:
                break
        url = lines[-1].split(" on ", 1)[1].split(" ", 1)[0]
        result = run_cli("eval", "policy=remote", f"policy.url={url}", "episodes=2", "max_steps=200", "camera_height=24",
                         "camera_width=32", "video_episodes=0", f"hydra.run.dir={tmp_path / 'eval'}", env={"VIDAR_API_KEY": key})
        assert result.returncode == 0, result.stderr[-2000:]
        assert "remote on transfer_cube/clean: success rate" in result.stdout
        output = server.communicate(timeout=60)[0]
        assert server.returncode == 0 and "stopped after 4 replies" in output
    finally:
        server.kill()
    dumped = "".join(p.read_text() for p in (tmp_path / "serve").rglob("*") if p.is_file())
    assert "VIDAR_API_KEY" in dumped and key not in dumped and key not in "".join(lines) + output


# --- a server no client can stall -------------------------------------------------------------------


def _empty_maps(outer: int, inner: int | None = None) -> bytes:
    """msgpack of `outer` empty maps in one array, or `outer` arrays of `inner` empty maps (1 byte per map)."""
    if inner is None:
        return b"\xdd" + outer.to_bytes(4, "big") + b"\x80" * outer
    return b"\xdc" + outer.to_bytes(2, "big") + (b"\xdc" + inner.to_bytes(2, "big") + b"\x80" * inner) * outer


def test_a_map_bomb_is_refused_at_once_while_another_client_is_served():
    bombs = {"8 million empty maps": _empty_maps(8_000_000), "3000 x 3000 empty maps": _empty_maps(3000, 3000)}
    with served(EchoPolicy()) as (url, server):
        with connect(url, open_timeout=TIMEOUT, max_size=None) as ws, connect(url, open_timeout=TIMEOUT) as other:
            ws.recv(timeout=TIMEOUT)
            other.recv(timeout=TIMEOUT)
            for name, bomb in bombs.items():
                start = time.perf_counter()
                ws.send(bomb)
                other.send(wire.pack(observation(5.0)))
                answered = wire.unpack(other.recv(timeout=TIMEOUT))
                reply = ws.recv(timeout=TIMEOUT)
                assert time.perf_counter() - start < 3.0, name
                assert np.all(answered["actions"] == 5.0)
                assert isinstance(reply, str) and ("maps and lists" in reply or "exceeds max_array_len" in reply), reply
        assert server.stats["errors"] == 2


def test_a_prompt_too_long_and_a_seed_out_of_range_are_bad_requests():
    huge = {**observation(), "prompt": "x" * 5000}
    with served(EchoPolicy()) as (url, _):
        client = WebsocketClientPolicy(url)
        with pytest.raises(RuntimeError, match="5000 characters; the server takes at most 2000"):
            client.infer(huge)
        with pytest.raises(RuntimeError, match="not a valid msgpack"):  # beyond msgpack's string cap: not decoded
            client.infer({**observation(), "prompt": "x" * (2**20 + 1)})
        with pytest.raises(RuntimeError, match=r"episode.seed` must be an integer in \[0, 2147483647\]"):
            client.infer({**observation(), "episode": {"seed": 2**62}})
        assert np.all(client.infer(observation(1.0))["actions"] == 1.0)


def test_the_byte_budget_lets_a_burst_through_and_then_holds_to_its_rate():
    now = [0.0]
    budget = ByteBudget(rate=1000, burst=2000, clock=lambda: now[0])
    assert budget.delay(1500) == 0 and budget.delay(500) == 0  # the burst
    assert budget.delay(1000) == pytest.approx(1.0)             # then 1000 bytes a second
    now[0] = 3.0                                                 # idle time refills it, up to the burst
    assert budget.delay(2000) == 0 and budget.delay(100) == pytest.approx(0.1)


def test_a_client_over_its_byte_rate_waits_while_another_is_answered_at_once():
    big = observation(1.0, size=(300, 400))  # three 300x400 frames: 1.08 MB a request
    size = len(wire.pack(big))
    with served(EchoPolicy(), max_bytes_per_s=2e6, max_message_bytes=2 * 2**20) as (url, server):
        flood: dict[str, float] = {}

        def flooder() -> None:
            client = WebsocketClientPolicy(url)
            start = time.perf_counter()
            for _ in range(6):  # 6.5 MB at 2 MB/s after a 2 MiB burst: over 2 s
                client.infer(big)
            flood["wall"] = time.perf_counter() - start

        thread = threading.Thread(target=flooder)
        thread.start()
        time.sleep(0.5)
        quiet = WebsocketClientPolicy(url)
        start = time.perf_counter()
        assert np.all(quiet.infer(observation(2.0))["actions"] == 2.0)
        quiet_s = time.perf_counter() - start
        thread.join(60)
    assert flood["wall"] >= (6 * size - 2 * 2**20) / 2e6 * 0.9 and server.stats["throttled"] >= 3
    assert quiet_s < 0.5 and counted(server, answered=7), server.stats
    with pytest.raises(ConfigError, match="max_mb_per_s must be a positive number"):
        PolicyServer(EchoPolicy(), reader(), max_bytes_per_s=0)


def test_an_idle_client_is_closed_and_its_slot_freed():
    with served(EchoPolicy(), max_clients=1, idle_timeout_s=0.5) as (url, server):
        with connect(url, open_timeout=TIMEOUT) as idle:
            idle.recv(timeout=TIMEOUT)
            with pytest.raises(ConnectionClosed) as closed:
                idle.recv(timeout=TIMEOUT)
            assert "idle for 0.5 s" in closed.value.rcvd.reason
        assert np.all(WebsocketClientPolicy(url).infer(observation(2.0))["actions"] == 2.0)  # the slot is free
        assert server.stats["idle_closed"] == 1


def test_max_requests_counts_answers_not_errors():
    with served(EchoPolicy(), max_requests=2) as (url, server):
        client = WebsocketClientPolicy(url)
        with pytest.raises(RuntimeError, match="missing key `state`"):
            client.infer({"images": observation()["images"], "prompt": "x"})
        client.infer(observation(1.0))
        client.infer(observation(2.0))
        deadline = time.perf_counter() + TIMEOUT
        while not server._loop.is_closed() and time.perf_counter() < deadline:
            time.sleep(0.05)
        assert server.stats["answered"] == 2 and server.stats["errors"] == 1 and server._loop.is_closed()
    # leaving `served` stops the server again: a server that stopped itself takes that calmly


def test_a_failing_chunk_info_fails_its_reply_only_and_timings_keep_their_names():
    class Reporting(EchoPolicy):
        fail = False

        def chunk_info(self):
            if Reporting.fail:
                raise KeyError("no plan")
            return {"timing": {"total": 0.25, "generation": 0.125}}

    with served(Reporting()) as (url, _):
        client = WebsocketClientPolicy(url)
        timing = client.infer(observation(1.0))["server_timing"]
        assert timing["policy_total_ms"] == 250.0 and timing["generation_ms"] == 125.0
        assert timing["total_ms"] != 250.0  # the server's own round trip, not the policy's
        Reporting.fail = True
        with pytest.raises(RuntimeError, match="policy error: KeyError"):
            client.infer(observation(2.0))
        Reporting.fail = False
        assert np.all(client.infer(observation(3.0))["actions"] == 3.0)  # the worker lives on
        health = json.loads(urllib.request.urlopen(url.replace("ws", "http", 1) + "/healthz", timeout=TIMEOUT).read())
        assert health["status"] == "ok"


def test_sigterm_stops_the_server_as_ctrl_c_does(cache_dir, tmp_path):
    import signal

    env = {**os.environ, "VIDAR_CACHE": str(cache_dir)}
    server = subprocess.Popen([sys.executable, "-m", "vidar", "serve", "port=0", f"hydra.run.dir={tmp_path}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        for line in server.stdout:
            if "vidar serve: policy scripted on ws://" in line:
                break
        server.send_signal(signal.SIGTERM)
        output = server.communicate(timeout=60)[0]
        assert server.returncode == 0 and "stopped after 0 replies" in output
    finally:
        server.kill()


def test_healthz_says_503_when_the_worker_is_gone():
    with served(EchoPolicy()) as (url, server):
        server._loop.call_soon_threadsafe(server._worker_task.cancel)
        time.sleep(0.2)
        with pytest.raises(urllib.error.HTTPError) as unavailable:
            urllib.request.urlopen(url.replace("ws", "http", 1) + "/healthz", timeout=TIMEOUT)
        assert unavailable.value.code == 503 and json.loads(unavailable.value.read())["status"] == "worker stopped"
        with pytest.raises(RuntimeError, match="the policy's worker stopped"):
            WebsocketClientPolicy(url).infer(observation(1.0))


def test_a_remote_policy_that_loses_its_connection_mid_episode_fails_loudly_or_resumes_when_told():
    with served(EchoPolicy()) as (url, _):
        for resume in (False, True):
            remote = RemotePolicy(url, timeout_s=TIMEOUT, resume_on_reconnect=resume)
            remote.reset(EpisodeContext("transfer_cube", 5))
            assert np.all(remote.act(_sim_observation(1.0), "x") == 1.0)
            remote.close()  # the network drops between two chunks
            if not resume:
                with pytest.raises(RemoteError, match="lost mid-episode.*resume_on_reconnect=true"):
                    remote.act(_sim_observation(2.0), "x")
            else:
                assert np.all(remote.act(_sim_observation(2.0), "x") == 2.0)
            remote.close()


def test_a_slow_episode_start_does_not_hold_the_other_robots():
    class SlowStart(EchoPolicy):  # its reset waits for the test (e.g. replay rendering its expert episode)
        entered, release = threading.Event(), threading.Event()  # class-wide: each connection acts on a copy
        released: list[bool] = []

        def reset(self, context):
            super().reset(context)
            if context.seed == 99:
                SlowStart.entered.set()
                SlowStart.released.append(SlowStart.release.wait(TIMEOUT))

    with served(SlowStart()) as (url, _):
        other = WebsocketClientPolicy(url)
        other.infer(observation(1.0))  # its episode has started
        slow = threading.Thread(target=lambda: WebsocketClientPolicy(url).infer(
            {**observation(2.0), "episode": {"seed": 99}}))
        slow.start()
        assert SlowStart.entered.wait(TIMEOUT)
        assert np.all(other.infer(observation(3.0))["actions"] == 3.0)  # answered while the slow reset waits
        SlowStart.release.set()
        slow.join(TIMEOUT)
    assert SlowStart.released == [True]  # the test ended the slow reset, not its wait's timeout
