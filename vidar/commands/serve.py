"""`python -m vidar serve policy=... [host= port=]`: a policy answered over openpi's websocket protocol."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig


log = logging.getLogger(__name__)


def serve(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Build `cfg.policy` and serve it until Ctrl-C (or `max_requests` replies); returns the server's counters."""
    from vidar.embodiment import get_embodiment
    from vidar.errors import ConfigError
    from vidar.policies import EpisodeContext, build_policy, embodiment_of
    from vidar.serve.messages import RequestReader
    from vidar.serve.server import PolicyServer, require_api_key

    api_key = os.environ.get(str(cfg.api_key_env)) if cfg.get("api_key_env") else None
    require_api_key(str(cfg.host), api_key, str(cfg.api_key_env))  # before any weights load
    size = (cfg.camera_height, cfg.camera_width)
    if (size[0] is None) != (size[1] is None):
        raise ConfigError("set both camera_height and camera_width, or neither")
    client = get_embodiment(str(cfg.embodiment)) if cfg.get("embodiment") else None  # unknown names fail early
    name = str(cfg.policy.get("name", "policy"))
    policy = build_policy(cfg.policy)
    cameras = cfg.get("cameras")
    reader = RequestReader(
        embodiment_of(policy), cameras=None if cameras is None else dict(cameras),
        camera_size=None if size[0] is None else size, prompt=cfg.get("prompt"),
        default_episode=EpisodeContext(str(cfg.task), int(cfg.seed), str(cfg.split)),
        require_all_cameras=cfg.require_all_cameras, client=client,
    )
    server = PolicyServer(
        policy, reader, host=str(cfg.host), port=int(cfg.port), api_key=api_key, max_batch=int(cfg.max_batch),
        max_message_bytes=int(float(cfg.max_message_mb) * 2**20), max_clients=int(cfg.max_clients),
        max_requests=cfg.get("max_requests"), policy_name=name, idle_timeout_s=cfg.idle_timeout_s,
        max_bytes_per_s=None if cfg.get("max_mb_per_s") is None else float(cfg.max_mb_per_s) * 1e6,
    )
    secured = "API key required" if api_key else "no API key (loopback only)"
    try:
        server.serve_forever(ready=lambda url: print(f"vidar serve: policy {name} on {url} ({secured}; "
                                                      f"health: {url.replace('ws', 'http', 1)}/healthz)", flush=True))
    except KeyboardInterrupt:
        pass
    print(f"vidar serve: stopped after {server.stats['answered']} replies to {server.stats['connections']} clients "
          f"({server.stats['errors']} errors)", flush=True)
    return dict(server.stats)
