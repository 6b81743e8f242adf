"""The `vlm` reranker against a local OpenAI-compatible server (127.0.0.1, bounded requests and timeouts)."""

from __future__ import annotations

import json
import logging
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch

from vidar.errors import ConfigError
from vidar.rerank import Candidates
from vidar.rerank.vlm import VLMReranker, parse_index

KEY = "sk-test-secret-0123456789"


class ChatServer:
    """Answers POST /v1/chat/completions from a script: ("reply", text) | ("status", code) | ("sleep", seconds)."""

    def __init__(self) -> None:
        self.script: list[tuple[str, object]] = []
        self.requests: list[dict] = []
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's name)
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                owner.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                kind, value = owner.script.pop(0) if owner.script else ("status", 503)
                if kind == "sleep":
                    time.sleep(float(value))
                    kind, value = "reply", "0"
                if kind == "status":
                    self.send_response(int(value))
                    self.send_header("Content-Type", "application/json")
                    self.end_headers()
                    self.wfile.write(b'{"error": {"message": "server error"}}')
                    return
                reply = {"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                         "choices": [{"index": 0, "finish_reason": "stop",
                                      "message": {"role": "assistant", "content": value}}],
                         "usage": {"prompt_tokens": 100, "completion_tokens": 2, "total_tokens": 102}}
                data = json.dumps(reply).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()


@pytest.fixture
def server():
    chat = ChatServer()
    yield chat
    chat.server.shutdown()
    chat.server.server_close()


def three_candidates() -> Candidates:
    torch.manual_seed(0)
    videos = torch.rand(3, 8, 3, 36, 32) * 2 - 1
    return Candidates(videos, videos[0, 0].clone(), "pick up the red cube")


def reranker(server, **kwargs) -> VLMReranker:
    return VLMReranker(base_url=server.url, api_key_env="VIDAR_TEST_VLM_KEY", timeout=2.0, backoff=0.01, **kwargs)


def test_answers_are_parsed_robustly():
    assert parse_index("2", 3) == 2 and parse_index("The best is video 1.", 3) == 1
    assert parse_index("7", 3) is None and parse_index("none of them", 3) is None and parse_index("", 3) is None


def test_a_good_reply_picks_the_index_and_counts_tokens_and_latency(server, monkeypatch):
    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    server.script = [("reply", "Video 2")]
    vlm = reranker(server)
    ranking = vlm.rank(three_candidates())
    assert ranking.best == 2 and ranking.scores.tolist() == [0.0, 0.0, 1.0]
    assert ranking.details[2]["prompt_tokens"] == 100 and ranking.details[2]["requests"] == 1
    request = server.requests[0]
    assert request["path"] == "/v1/chat/completions" and request["auth"] == f"Bearer {KEY}"
    content = request["body"]["messages"][0]["content"]
    images = [c for c in content if c["type"] == "image_url"]
    assert len(images) == 3 * 6 and images[0]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    assert "appear or vanish abruptly" in content[0]["text"] and "smallest index" in content[0]["text"]
    assert vlm.calls[0]["latency_s"] > 0 and vlm.calls[0]["completion_tokens"] == 2


@pytest.mark.parametrize("script, requests", [
    ([("reply", "they are all lovely")] * 3, 3),   # garbage, retried, then the fallback
    ([("reply", "5")] * 3, 3),                      # an index out of range
    ([("status", 500)] * 3, 3),                     # server errors
    ([("sleep", 3.0)], 1),                          # a timeout (max_retries=0 here)
])
def test_unusable_replies_retry_a_bounded_number_of_times_then_fall_back(server, monkeypatch, caplog, script, requests):
    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    server.script = list(script)
    vlm = reranker(server, max_retries=0 if script[0][0] == "sleep" else 2)
    with caplog.at_level(logging.WARNING, logger="vidar.rerank.vlm"):
        ranking = vlm.rank(three_candidates())
    assert len(server.requests) == requests and len(vlm.calls) == requests
    assert "falling back to HeuristicReranker" in caplog.text and "fallback" in ranking.details[0]
    assert "abrupt" in ranking.details[0]  # the heuristic's own terms decided
    assert KEY not in caplog.text and KEY not in json.dumps(ranking.details)


def test_a_later_good_reply_after_a_500_is_used(server, monkeypatch):
    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    server.script = [("status", 500), ("reply", "1")]
    ranking = reranker(server).rank(three_candidates())
    assert ranking.best == 1 and ranking.details[1]["requests"] == 2


def test_a_missing_key_is_a_config_error_at_build_and_a_key_gone_later_falls_back(server, monkeypatch, caplog,
                                                                                   compose_config):
    monkeypatch.delenv("VIDAR_TEST_VLM_KEY", raising=False)
    with pytest.raises(ConfigError, match="environment variable VIDAR_TEST_VLM_KEY, which is not set"):
        reranker(server)
    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    vlm = reranker(server)
    monkeypatch.delenv("VIDAR_TEST_VLM_KEY")  # unset while serving: counted, and the fallback decides
    with caplog.at_level(logging.WARNING, logger="vidar.rerank.vlm"):
        ranking = vlm.rank(three_candidates())
    assert server.requests == [] and "VIDAR_TEST_VLM_KEY" in caplog.text and "is not set" in caplog.text
    assert len(ranking.scores) == 3 and vlm.fallbacks == 1
    node = compose_config("reranker=vlm").reranker  # the config names the variable, never holds the key
    assert node.params.api_key_env == "OPENAI_API_KEY" and "key" not in {k for k in node.params if k != "api_key_env"}


def test_on_error_raise_makes_a_failed_ranking_an_error_and_the_call_log_is_bounded(server, monkeypatch):
    from vidar.rerank.vlm import RerankError

    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    server.script = [("reply", "no idea")]
    with pytest.raises(RerankError, match="no ranking.*on_error=raise"):
        reranker(server, max_retries=0, on_error="raise").rank(three_candidates())
    server.script = [("reply", "1")] * 5
    vlm = reranker(server, max_calls_kept=2)
    for _ in range(5):
        vlm.rank(three_candidates())
    assert len(vlm.calls) == 2 and vlm.fallbacks == 0
    with pytest.raises(ConfigError, match="on_error must be one of fallback, raise"):
        reranker(server, on_error="ignore")


def test_fallbacks_are_counted_in_the_evaluations_results_and_each_robot_keeps_its_own_call_log(server, monkeypatch,
                                                                                                tiny_run, tmp_path):
    from vidar.policies.base import build_policy, fork
    from vidar.sim.evaluate import evaluate_policy

    monkeypatch.setenv("VIDAR_TEST_VLM_KEY", KEY)
    policy = build_policy({"name": "vidar", "run": str(tiny_run), "candidates": 2, "steps": 1, "num_frames": 5,
                           "device": "cpu", "mode": "open_loop",
                           "reranker": {"name": "vlm", "params": {"base_url": server.url, "api_key_env": "VIDAR_TEST_VLM_KEY",
                                                                  "timeout": 2.0, "max_retries": 0, "frames": 5}}})
    served = fork(policy)
    assert served.reranker is not policy.reranker and served.reranker.calls is not policy.reranker.calls
    # the endpoint answers 503 to everything: every plan is decided by the fallback, and counted
    results = evaluate_policy(policy, "transfer_cube", episodes=1, max_steps=12, camera_height=24, camera_width=32,
                              out_dir=tmp_path, video_episodes=0, progress=False)
    plans = len(results["per_episode"][0]["policy"]["chunks"])
    assert plans >= 1 and results["fallbacks"] == plans == policy.reranker.fallbacks
    assert json.loads((tmp_path / "results.json").read_text())["fallbacks"] == plans
    assert served.reranker.fallbacks == 0 and len(served.reranker.calls) == 0
