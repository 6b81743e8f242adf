"""`vlm`: a vision-language model picks the best candidate, as in the paper (GPT-4o), through any
OpenAI-compatible chat-completions endpoint (OpenAI, vLLM, Ollama, ...) with the `openai` client.

The model sees the paper's ranking criteria (physical accuracy, agreement with the instruction,
consistency across the three views, no objects or colour blocks that appear or vanish abruptly, ties
to the smallest index) and `frames` uniformly sampled frames of every candidate as JPEG images, and
answers with an index, parsed robustly. Calls time out, are retried a bounded number of times with
exponential backoff, and when no usable answer comes (no key, errors, garbage, an index out of range)
the `fallback` reranker decides, the reason is logged and `fallbacks` counts it (`on_error=raise` makes it an
error instead). The API key is read from the environment variable `api_key_env`: a variable unset when the
reranker is built is a ConfigError; it is read again at each call and never enters a config, a log, a
checkpoint or a results file. The latest `max_calls_kept` calls' latency and token counts are kept in
`calls`, and each ranking's in its details.
"""

from __future__ import annotations

import base64
import collections
import copy
import logging
import os
import re
import time
from typing import Any

import torch

from vidar.errors import ConfigError, VidarError
from vidar.rerank.base import Candidates, Ranking, Reranker
from vidar.rerank.clip import uniform_frames
from vidar.video.io import to_uint8

log = logging.getLogger(__name__)

PROMPT = (
    "You are shown {k} candidate videos that a robot imagined for the task: \"{instruction}\". Every frame "
    "holds three views: a fixed rear camera on top, and the left and right arm cameras below it. Pick the "
    "video of the highest quality, judged on physical accuracy, agreement with the task description and "
    "consistency across the three views (no objects or colour blocks that appear or vanish abruptly). If "
    "several are equally good, pick the one with the smallest index. Answer with the index alone, a number "
    "from 0 to {last}."
)


def parse_index(answer: str, k: int) -> int | None:
    """The candidate index in a model's answer (the first integer), or None when there is none in 0..k-1."""
    match = re.search(r"-?\d+", answer or "")
    if match is None:
        return None
    index = int(match.group())
    return index if 0 <= index < k else None


def jpeg_data_url(frame: torch.Tensor, quality: int = 85) -> str:
    """A frame [3, H, W] in [-1, 1] as a base64 JPEG data URL."""
    from torchvision.io import encode_jpeg

    pixels = to_uint8(frame).cpu()
    data = encode_jpeg(pixels, quality=quality).numpy().tobytes()
    return "data:image/jpeg;base64," + base64.b64encode(data).decode("ascii")


ON_ERROR = ("fallback", "raise")
"""What the VLM reranker does when the endpoint gives no ranking: the fallback reranker decides, or an error."""


class RerankError(VidarError):
    """The reranker could not rank and was told not to fall back."""


class VLMReranker(Reranker):
    """Ask a chat-completions VLM for the best of K candidates; the chosen one scores 1, the others 0."""

    def __init__(self, model: str = "gpt-4o", base_url: str | None = None, api_key_env: str = "OPENAI_API_KEY",
                 frames: int = 6, timeout: float = 60.0, max_retries: int = 2, backoff: float = 1.0,
                 max_tokens: int = 16, detail: str = "low", fallback: str | None = "heuristic",
                 on_error: str = "fallback", max_calls_kept: int = 256) -> None:
        if on_error not in ON_ERROR:
            raise ConfigError(f"reranker.params.on_error must be one of {', '.join(ON_ERROR)}, got {on_error!r}")
        if not os.environ.get(api_key_env):
            raise ConfigError(f"reranker=vlm reads its API key from the environment variable {api_key_env}, which is "
                              f"not set: export {api_key_env}=<key> (the key never enters a config), point "
                              "reranker.params.api_key_env at the variable that holds it, or choose another reranker")
        if not 5 <= int(frames) <= 7:
            log.warning("reranker=vlm with %d frames per video; the paper samples 5-7", frames)
        if int(max_retries) < 0 or float(timeout) <= 0:
            raise ConfigError(f"reranker=vlm needs timeout > 0 and max_retries >= 0, got {timeout}, {max_retries}")
        self.model, self.base_url, self.api_key_env = model, base_url, api_key_env
        self.frames, self.timeout, self.max_retries = int(frames), float(timeout), int(max_retries)
        self.backoff, self.max_tokens, self.detail = float(backoff), int(max_tokens), detail
        self.fallback = _fallback(fallback)
        self.on_error = on_error
        self.calls: collections.deque[dict[str, Any]] = collections.deque(maxlen=int(max_calls_kept))
        """The latest calls (a long-running server keeps only these)."""
        self.fallbacks = 0
        """Rankings the endpoint could not give, decided by `fallback` (counted; details carry the reason)."""

    def fork(self) -> VLMReranker:
        """The same endpoint for another episode stream (a served robot), with its own call log and count."""
        clone = copy.copy(self)
        clone.calls = collections.deque(maxlen=self.calls.maxlen)
        clone.fallbacks = 0
        return clone

    def rank(self, candidates: Candidates) -> Ranking:
        k = len(candidates)
        index, reason, stats = self._ask(candidates)
        if index is None:
            if self.on_error == "raise":
                raise RerankError(f"reranker=vlm got no ranking: {reason} (reranker.params.on_error=raise)")
            self.fallbacks += 1
            log.warning("reranker=vlm: %s; falling back to %s", reason,
                        type(self.fallback).__name__ if self.fallback else "the first candidate")
            ranking = self.fallback.rank(candidates) if self.fallback else Ranking(
                torch.zeros(k), [{"score": 0.0} for _ in range(k)])
            for detail in ranking.details:
                detail.update(fallback=reason, **stats)
            return ranking
        scores = torch.zeros(k)
        scores[index] = 1.0
        return Ranking(scores, [{"vote": float(i == index), "score": float(i == index), **stats} for i in range(k)])

    # --- the endpoint --------------------------------------------------------------------------

    def messages(self, candidates: Candidates) -> list[dict[str, Any]]:
        """The chat request: the ranking prompt, then every candidate's sampled frames as images."""
        k = len(candidates)
        content: list[dict[str, Any]] = [{"type": "text", "text": PROMPT.format(
            k=k, instruction=candidates.instruction, last=k - 1)}]
        index = uniform_frames(candidates.videos.shape[1], self.frames)
        for i, video in enumerate(candidates.videos):
            content.append({"type": "text", "text": f"Video {i}:"})
            content.extend({"type": "image_url", "image_url": {"url": jpeg_data_url(video[j]), "detail": self.detail}}
                           for j in index)
        return [{"role": "user", "content": content}]

    def _ask(self, candidates: Candidates) -> tuple[int | None, str, dict[str, Any]]:
        """(index or None, why not, call stats) after at most 1 + max_retries requests."""
        key = os.environ.get(self.api_key_env)
        if not key:
            return None, f"the environment variable {self.api_key_env} holding the API key is not set", {}
        from openai import OpenAI

        client = OpenAI(api_key=key, base_url=self.base_url, timeout=self.timeout, max_retries=0)
        messages, reason = self.messages(candidates), "no answer"
        stats: dict[str, Any] = {"requests": 0, "latency_s": 0.0, "prompt_tokens": 0, "completion_tokens": 0}
        for attempt in range(self.max_retries + 1):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            start = time.perf_counter()
            call: dict[str, Any] = {"attempt": attempt}
            try:
                reply = client.chat.completions.create(model=self.model, messages=messages, temperature=0,
                                                       max_tokens=self.max_tokens)
                answer = (reply.choices[0].message.content or "") if reply.choices else ""
                usage = reply.usage
                call.update(prompt_tokens=getattr(usage, "prompt_tokens", 0) or 0,
                            completion_tokens=getattr(usage, "completion_tokens", 0) or 0, answer=answer[:80])
                index = parse_index(answer, len(candidates))
                reason = "ok" if index is not None else f"the answer {answer[:40]!r} names no index in 0..{len(candidates) - 1}"
            except Exception as exc:  # the client's APIError, APITimeoutError, APIConnectionError, ...
                index, reason = None, f"{type(exc).__name__}: {str(exc)[:120]}"
            call.update(latency_s=round(time.perf_counter() - start, 4), status=reason)
            self.calls.append(call)
            stats["requests"] += 1
            stats["latency_s"] = round(stats["latency_s"] + call["latency_s"], 4)
            stats["prompt_tokens"] += call.get("prompt_tokens", 0)
            stats["completion_tokens"] += call.get("completion_tokens", 0)
            if index is not None:
                return index, "ok", stats
        return None, f"{reason} (after {stats['requests']} requests)", stats


def _fallback(name: str | None) -> Reranker | None:
    """The model-free reranker used when the VLM gives no usable answer."""
    if name in (None, "none"):
        return None
    if name != "heuristic":
        raise ConfigError(f"reranker=vlm falls back to heuristic or none, got {name!r}")
    from vidar.rerank.heuristic import HeuristicReranker

    return HeuristicReranker()
