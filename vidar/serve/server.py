"""A policy behind openpi's websocket protocol: several robots at once, requests answered in arrival order.

On connect the server sends its metadata (action dimension, chunk length, control rate, cameras); then
every binary message is a request (`vidar.serve.messages`) and the reply is the msgpack map
`{"actions": [n, action_dim], "chosen", "score", "scores", "server_timing": {..._ms}, "request_id"}`. A bad
message gets a text frame naming the problem (openpi-client raises it as a RuntimeError) and the
connection stays open. Each connection is one episode stream with its own copy of the policy
(`policies.base.fork`, sharing the models). One worker thread runs the policy: requests wait in one
first-in first-out queue, and up to `max_batch` requests waiting together go to the policy at once
(`policies.base.act_batch`: one batched sampling call for the Vidar policy). `/healthz` answers from
the event loop without touching the policy.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import ipaddress
import itertools
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import websockets
from websockets.asyncio.server import Request as HttpRequest
from websockets.asyncio.server import Response, ServerConnection, serve
from websockets.frames import CloseCode

from vidar import wire
from vidar.errors import ConfigError, VidarError
from vidar.policies.base import Policy, act_batch, embodiment_of, fork, unwrap
from vidar.protocol import check_chunk
from vidar.serve.messages import BadRequest, Request, RequestReader

log = logging.getLogger(__name__)

HARD_LIMIT_FACTOR = 4  # messages beyond this many times max_message_bytes close the connection (websockets' max_size)
MAX_QUEUE = 2  # frames websockets buffers per connection: at most MAX_QUEUE x max_size bytes a client can park here
SHUTDOWN_WAIT_S = 30.0  # how long a stopping server waits for the policy job that is running


def is_loopback(host: str) -> bool:
    """Whether `host` is reachable from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_api_key(host: str, api_key: str | None, env_name: str = "VIDAR_API_KEY") -> None:
    """A server reachable beyond this machine needs an API key: ConfigError otherwise (before anything loads)."""
    if not is_loopback(host) and not api_key:
        raise ConfigError(f"host={host} serves other machines and needs an API key: export {env_name}=<key> "
                          "(the clients send it as 'Authorization: Api-Key <key>'), or bind host=127.0.0.1")


class ByteBudget:
    """A connection's byte-rate budget (a token bucket): `rate` bytes a second, bursts of up to `burst` bytes.

    `delay(n)` spends n bytes and says how long to wait before the message is read: while the handler waits,
    websockets reads at most its queue ahead and TCP holds the client back, so one client sending valid,
    maximal messages as fast as it can cannot take the cores from the others.
    """

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = float(rate), float(burst), clock
        self.tokens, self.at = self.burst, clock()

    def delay(self, size: int) -> float:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate) - size
        self.at = now
        return 0.0 if self.tokens >= 0 else -self.tokens / self.rate


@dataclass
class Session:
    """One connected robot: its own copy of the policy and where its episode stands."""

    number: int
    policy: Policy
    started: bool = False
    requests: int = 0
    prev_total_ms: float | None = None
    budget: ByteBudget | None = None


@dataclass
class Job:
    """A decoded request waiting for the worker."""

    session: Session
    request: Request
    received: float
    future: asyncio.Future
    cancelled: bool = False
    enqueued: float = field(default_factory=time.perf_counter)


class PolicyServer:
    """`vidar serve`: a policy answered over websockets + msgpack (see the module docstring)."""

    def __init__(
        self,
        policy: Policy,
        reader: RequestReader,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        max_batch: int = 1,
        max_message_bytes: int = 16 * 2**20,
        max_clients: int = 64,
        max_requests: int | None = None,
        policy_name: str = "policy",
        idle_timeout_s: float | None = 300.0,
        max_bytes_per_s: float | None = 64e6,
    ) -> None:
        require_api_key(host, api_key)
        if idle_timeout_s is not None and not float(idle_timeout_s) > 0:
            raise ConfigError(f"serve.idle_timeout_s must be a positive number of seconds or null, got {idle_timeout_s}")
        if max_bytes_per_s is not None and not float(max_bytes_per_s) > 0:
            raise ConfigError(f"serve.max_mb_per_s must be a positive number or null, got {max_bytes_per_s / 1e6:g}")
        if int(max_batch) < 1 or int(max_clients) < 1 or int(max_message_bytes) < 1024:
            raise ConfigError("serve.max_batch and serve.max_clients must be positive and serve.max_message_mb at "
                              f"least 0.001, got {max_batch}, {max_clients}, {max_message_bytes / 2**20:.4f}")
        spec, client = embodiment_of(policy), reader.client
        if client.action_dim != spec.action_dim:
            raise ConfigError(f"serve.embodiment {client.name!r} takes {client.action_dim} actions but policy "
                              f"{policy_name} emits {spec.action_dim} ({spec.name!r}); serve a run of that robot, or "
                              "set serve.embodiment to the policy's")
        wire.hide_credentials()
        self.policy, self.reader = policy, reader
        self.host, self.port = host, int(port)
        self._api_key = api_key.encode() if api_key else None
        self.max_batch, self.max_clients = int(max_batch), int(max_clients)
        self.max_message_bytes = int(max_message_bytes)
        self.max_requests = None if max_requests is None else int(max_requests)
        self.policy_name = policy_name
        self.idle_timeout_s = None if idle_timeout_s is None else float(idle_timeout_s)
        self.max_bytes_per_s = None if max_bytes_per_s is None else float(max_bytes_per_s)
        self.stats = {"connections": 0, "refused": 0, "requests": 0, "answered": 0, "errors": 0, "batches": 0,
                      "batched_requests": 0, "dropped": 0, "idle_closed": 0, "throttled": 0}
        self._numbers = itertools.count()
        self._sessions: set[int] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._queue: asyncio.Queue[Job] | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._decoder: concurrent.futures.ThreadPoolExecutor | None = None
        self._worker_task: asyncio.Task | None = None

    # --- what clients are told -----------------------------------------------------------------

    def metadata(self) -> dict[str, Any]:
        """Sent once on connect: what the server expects and returns."""
        from vidar import __version__

        steps = getattr(self.policy, "chunk_steps", None)
        size = self.reader.camera_size or getattr(self.policy, "camera_size", None)
        client = self.reader.client
        return {
            "server": "vidar", "version": __version__, "policy": self.policy_name, "embodiment": client.name,
            "action_dim": client.action_dim, "state_dim": client.state_dim, "action_horizon": steps,
            "control_hz": client.control_hz, "action_names": list(client.action_names),
            "cameras": list(self.reader.cameras), "image_size": None if size is None else [int(n) for n in size],
            "image_format": "uint8 [H, W, 3] or [3, H, W]", "prompt_required": self.reader.prompt is None,
            "max_message_bytes": self.max_message_bytes, "max_batch": self.max_batch,
        }

    def health(self, detailed: bool = True) -> dict[str, Any]:
        """/healthz: alive (`status`: ok, or `worker stopped` when the policy's worker died) and, for a caller with
        the API key (anyone when the server has none), how busy."""
        worker_ok = self._worker_task is None or not self._worker_task.done()
        status = {"status": "ok" if worker_ok else "worker stopped"}
        if not detailed:
            return status
        queued = self._queue.qsize() if self._queue is not None else 0
        return {**status, "policy": self.policy_name, "clients": len(self._sessions), "queued": queued,
                **{k: self.stats[k] for k in ("requests", "answered", "errors")}}

    # --- running -------------------------------------------------------------------------------

    def serve_forever(self, ready: Callable[[str], None] | None = None) -> None:
        """Serve until stopped (Ctrl-C, SIGTERM, or `max_requests` answered)."""
        asyncio.run(self.run(ready, signals=threading.current_thread() is threading.main_thread()))

    async def run(self, ready: Callable[[str], None] | None = None, signals: bool = False) -> None:
        """Serve in the running event loop; `ready(url)` is called once the socket listens. With `signals`, SIGTERM
        stops the server as Ctrl-C does (open connections are closed, the worker is stopped)."""
        self._loop = asyncio.get_running_loop()
        self._stop, self._queue = asyncio.Event(), asyncio.Queue()
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="vidar-policy")
        self._decoder = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="vidar-decode")
        if signals:
            import signal

            self._loop.add_signal_handler(signal.SIGTERM, self._stop.set)
        worker = self._worker_task = asyncio.create_task(self._worker())
        try:
            async with serve(self._handler, self.host, self.port, compression=None,
                             max_size=self.max_message_bytes * HARD_LIMIT_FACTOR, max_queue=MAX_QUEUE,
                             process_request=self._process_request) as server:
                self.port = server.sockets[0].getsockname()[1]
                log.info("vidar serve: %s on %s (max_batch %d)", self.policy_name, self.url, self.max_batch)
                if ready is not None:
                    ready(self.url)
                await self._stop.wait()
        finally:
            worker.cancel()
            await self._drain_pools()

    async def _drain_pools(self, timeout_s: float = SHUTDOWN_WAIT_S) -> None:
        """Cancel the queued work of both thread pools and let the running jobs end while the event loop still
        takes their results (a job finishing after the loop closed raises in its thread); a job running past
        `timeout_s` is left to end on its own."""
        def drain() -> None:
            for pool in (self._executor, self._decoder):
                pool.shutdown(wait=True, cancel_futures=True)

        try:
            await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, drain), timeout_s)
        except asyncio.TimeoutError:
            log.warning("vidar serve: a policy job still runs %.0f s after the stop; not waiting for it", timeout_s)

    @property
    def url(self) -> str:
        """ws://host:port the server listens on."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def stop(self) -> None:
        """Stop serving (thread-safe). Nothing to do once the server has stopped itself (`max_requests`)."""
        loop, stop = self._loop, self._stop
        if loop is None or stop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(stop.set)
        except RuntimeError:  # the loop closed between the check and the call: the server has stopped
            pass

    # --- connections ---------------------------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: HttpRequest) -> Response | None:
        """/healthz, and the API key checked before the websocket upgrade (401 without it: no 101 first)."""
        authorized = self._authorized(request.headers.get_all("Authorization"))
        if request.path.split("?")[0] == "/healthz":
            health = self.health(detailed=authorized)
            code = http.HTTPStatus.OK if health["status"] == "ok" else http.HTTPStatus.SERVICE_UNAVAILABLE
            return connection.respond(code, json.dumps(health) + "\n")
        if not authorized:
            self.stats["refused"] += 1
            log.warning("vidar serve: refused a connection from %s: missing or wrong API key", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                      "missing or wrong API key: send one header 'Authorization: Api-Key <key>'\n")
        return None

    def _authorized(self, headers: Sequence[str]) -> bool:
        """Whether the request carries exactly one Authorization header with the key (always, without a key)."""
        if self._api_key is None:
            return True
        if len(headers) != 1:
            return False
        scheme, _, given = headers[0].strip().partition(" ")
        if scheme.lower() not in ("api-key", "bearer"):
            return False
        return hmac.compare_digest(given.strip().encode(), self._api_key)

    async def _handler(self, connection: ServerConnection) -> None:
        if len(self._sessions) >= self.max_clients:
            self.stats["refused"] += 1
            await connection.close(CloseCode.TRY_AGAIN_LATER,
                                   f"the server already serves {self.max_clients} clients (serve.max_clients)")
            return
        policy = await self._loop.run_in_executor(self._decoder, fork, self.policy)  # a deep copy can take a while
        budget = None if self.max_bytes_per_s is None else ByteBudget(  # a burst: a second's worth, or one
            self.max_bytes_per_s, max(self.max_bytes_per_s, self.max_message_bytes))  # message of the largest size
        session = Session(next(self._numbers), policy, budget=budget)
        self._sessions.add(session.number)
        self.stats["connections"] += 1
        log.info("vidar serve: client %d connected from %s", session.number, connection.remote_address)
        try:
            await connection.send(wire.pack(self.metadata()))
            while True:
                try:
                    message = await asyncio.wait_for(connection.recv(), self.idle_timeout_s)
                except asyncio.TimeoutError:  # (TimeoutError itself on Python 3.11+)
                    self.stats["idle_closed"] += 1
                    log.info("vidar serve: client %d sent nothing for %g s; closing", session.number,
                             self.idle_timeout_s)
                    await connection.close(CloseCode.GOING_AWAY, f"idle for {self.idle_timeout_s:g} s "
                                                                 "(serve.idle_timeout_s); reconnect to go on")
                    break
                wait = session.budget.delay(len(message)) if session.budget is not None else 0.0
                if wait > 0:  # over its byte rate: not read until its budget allows
                    self.stats["throttled"] += 1
                    await asyncio.sleep(wait)
                reply = await self._answer(session, message, connection)
                if reply is None:
                    break
                await connection.send(reply)
                if isinstance(reply, bytes):
                    self._count_answer()
        except websockets.ConnectionClosed:
            pass
        finally:
            self._sessions.discard(session.number)
            log.info("vidar serve: client %d gone after %d requests", session.number, session.requests)

    def _count_answer(self) -> None:
        self.stats["answered"] += 1
        if self.max_requests is not None and self.stats["answered"] >= self.max_requests and self._stop is not None:
            self._stop.set()

    async def _answer(self, session: Session, message: bytes | str, connection: ServerConnection) -> bytes | str | None:
        """The reply to one message (a text frame for a bad one); None when the client left while it waited."""
        received = time.perf_counter()
        self.stats["requests"] += 1
        session.requests += 1
        try:
            if isinstance(message, str):
                raise BadRequest("got a text frame; send binary msgpack (openpi_client.msgpack_numpy.packb)")
            request = await self._loop.run_in_executor(self._decoder, self._read, message)
        except VidarError as error:
            self.stats["errors"] += 1
            log.info("vidar serve: client %d: bad request: %s", session.number, error)
            return f"vidar serve: bad request: {error}"
        except Exception as error:  # a message no check foresaw: an error reply, never a dropped connection
            self.stats["errors"] += 1
            log.exception("vidar serve: client %d: unreadable request", session.number)
            return f"vidar serve: bad request: could not read it ({type(error).__name__}: {error})"
        job = Job(session, request, received, self._loop.create_future())
        if not self._worker_task or self._worker_task.done():
            self.stats["errors"] += 1
            return "vidar serve: the policy's worker stopped; restart the server"
        if request.episode is not None or not session.started:  # a slow reset (replay renders the expert) must
            try:                                                 # not hold the worker the other robots wait on
                await self._loop.run_in_executor(self._decoder, self._start_episode, job)
            except Exception as error:  # noqa: BLE001 - the request's error reply; the connection stays open
                self.stats["errors"] += 1
                return self._policy_error(job, error)
        await self._queue.put(job)
        closed = asyncio.ensure_future(connection.wait_closed())
        try:
            await asyncio.wait({job.future, closed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            closed.cancel()
        if not job.future.done():  # the client left: its queued request is skipped, a running one discarded
            job.cancelled = True
            self.stats["dropped"] += 1
            return None
        reply = job.future.result()
        if isinstance(reply, str):
            self.stats["errors"] += 1
            return reply
        total_ms = (time.perf_counter() - received) * 1000
        reply["server_timing"]["total_ms"] = round(total_ms, 3)
        if session.prev_total_ms is not None:
            reply["server_timing"]["prev_total_ms"] = round(session.prev_total_ms, 3)
        session.prev_total_ms = total_ms
        if request.request_id is not None:
            reply["request_id"] = request.request_id
        try:
            return wire.pack(reply)
        except (VidarError, TypeError, ValueError) as error:  # a policy's chunk_info that cannot travel
            self.stats["errors"] += 1
            log.warning("vidar serve: client %d: the reply cannot be sent: %s", session.number, error)
            return f"vidar serve: policy error: its reply cannot be sent ({type(error).__name__}: {error})"

    def _read(self, message: bytes) -> Request:
        """Decode and check one request (in a decoding thread, never on the event loop)."""
        return self.reader.read(wire.unpack(message, self.max_message_bytes))

    # --- the worker ----------------------------------------------------------------------------

    async def _worker(self) -> None:
        while True:
            batch = [await self._queue.get()]
            while len(batch) < self.max_batch and not self._queue.empty():
                batch.append(self._queue.get_nowait())
            batch = [job for job in batch if not job.cancelled]
            if not batch:
                continue
            self.stats["batches"] += 1
            self.stats["batched_requests"] += len(batch)
            try:
                replies = await self._loop.run_in_executor(self._executor, self._act, batch)
            except Exception as error:  # noqa: BLE001 - the worker must outlive any batch
                log.exception("vidar serve: a batch of %d requests failed outside the policy", len(batch))
                replies = [f"vidar serve: server error: {type(error).__name__}: {error}"] * len(batch)
            for job, reply in zip(batch, replies):
                if not job.future.done():
                    job.future.set_result(reply)

    def _act(self, batch: Sequence[Job]) -> list[dict[str, Any] | str]:
        """Replies for a batch (in the worker thread; new episodes were reset before): act together once, then
        each reply on its own.

        A request the policy failed on alone (its `act_batch` entry is an exception), a chunk that fails its
        check, or a reply whose `chunk_info()` fails, is an error for that request only; the others are answered
        from the same call, nothing is acted on twice.
        """
        start = time.perf_counter()
        outcomes = act_batch([job.session.policy for job in batch], [job.request.observation for job in batch],
                             [job.request.instruction for job in batch])
        infer_ms = (time.perf_counter() - start) * 1000
        dim = embodiment_of(self.policy).action_dim
        replies: list[dict[str, Any] | str] = []
        for job, outcome in zip(batch, outcomes):
            try:
                chunk = self.reader.client.actions_from_model(check_chunk(unwrap(outcome), dim, self.policy_name))
                replies.append(self._reply(job, chunk, start, infer_ms, len(batch)))
            except Exception as error:  # noqa: BLE001 - a failed request fails its reply, not the worker
                replies.append(self._policy_error(job, error))
        return replies

    def _policy_error(self, job: Job, error: Exception) -> str:
        """The error reply for a request the policy failed on: one log line when the policy says why (a
        VidarError), the traceback for anything else."""
        if isinstance(error, VidarError):
            log.warning("vidar serve: client %d: policy error: %s", job.session.number, error)
        else:
            log.exception("vidar serve: the policy failed on a request of client %d", job.session.number)
        return f"vidar serve: policy error: {type(error).__name__}: {error}"

    def _start_episode(self, job: Job) -> None:
        """reset() the session's policy for the episode the request starts (in a decoding thread: the session waits
        for its reply, so nothing else uses its policy meanwhile)."""
        session, episode = job.session, job.request.episode
        if episode is not None or not session.started:
            context = episode or self.reader.default_episode
            if not context.instruction:
                context = replace(context, instruction=job.request.instruction)
            session.policy.reset(context)
            session.started = True

    @staticmethod
    def _reply(job: Job, chunk: np.ndarray, start: float, infer_ms: float, batch: int) -> dict[str, Any]:
        info_hook = getattr(job.session.policy, "chunk_info", None)
        info = dict(info_hook() or {}) if callable(info_hook) else {}
        own = {"infer", "queue", "total", "prev_total", "batch"}  # the server's: a policy's timing of the same name
        timing = {f"{'policy_' if k in own else ''}{k}_ms": round(float(v) * 1000, 3)  # is kept as policy_<name>_ms
                  for k, v in info.pop("timing", {}).items()}
        timing.update(infer_ms=round(infer_ms, 3), queue_ms=round((start - job.enqueued) * 1000, 3), batch=batch)
        return {"actions": chunk, **info, "server_timing": timing}


class BackgroundServer:
    """A PolicyServer on a thread of its own (tests, benchmarks, notebooks): `with BackgroundServer(s) as url:`."""

    def __init__(self, server: PolicyServer, timeout_s: float = 60.0) -> None:
        self.server, self.timeout_s = server, float(timeout_s)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __enter__(self) -> str:
        ready = threading.Event()

        def target() -> None:
            try:
                self.server.serve_forever(ready=lambda url: ready.set())
            except BaseException as error:  # noqa: BLE001 - handed to the thread that started the server
                self._error = error
                ready.set()

        self._thread = threading.Thread(target=target, name="vidar-serve", daemon=True)
        self._thread.start()
        if not ready.wait(self.timeout_s):
            raise RuntimeError(f"the policy server did not start within {self.timeout_s:g} s")
        if self._error is not None:
            raise self._error
        return self.server.url

    def __exit__(self, *exc: object) -> None:
        self.server.stop()
        if self._thread is not None:
            self._thread.join(self.timeout_s)
