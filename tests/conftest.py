"""Shared fixtures: the real Hydra configs, composed and shrunk for fast CPU tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from vidar.paths import config_dir

ROOT = Path(__file__).resolve().parents[1]


def load_bench(name: str):
    """bench/<name>.py as a module (the benches are scripts, not a package); bench/ goes on sys.path first, since
    some import their siblings (`from cpu_policy import paired`)."""
    import importlib.util

    folder = str(ROOT / "bench")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# Small enough for 2 CPU cores: 4 frames of 48x32 (tiny DiT patches of 8x8), a few steps.
TINY_DATA = [
    "data=synthetic", "callbacks=default", "data.num_frames=4", "data.height=48", "data.width=32", "data.batch_size=2", "data.samples_per_episode=2",
    "data.generate.episodes=3", "data.generate.num_steps=40",
    "data.mixture.0.generate.episodes=2", "data.mixture.0.generate.num_steps=40",
    "data.mixture.1.generate.episodes=2", "data.mixture.1.generate.num_steps=40",
    "video.sample_steps=2", "idm.train.batch_size=4", "idm.train.stride=4",
    "trainer.max_steps=2", "trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1",
]
TINY = [
    *TINY_DATA,
    "backbone.params.dim=64", "backbone.params.depth=1", "backbone.params.heads=2", "backbone.params.patch_size=[1,4,4]",
    "backbone.params.text_dim=16", "backbone.params.text_layers=1",
]
# The tiny DiT in a small frame autoencoder's latent space (backbone=latent_dit), 2x2 patches on its latents.
LATENT = ["backbone=latent_dit", "backbone.params.dim=64", "backbone.params.depth=1", "backbone.params.heads=2",
          "backbone.params.patch_size=[1,2,2]", "backbone.params.text_dim=16", "backbone.params.text_layers=1",
          "backbone.autoencoder.width=8", "backbone.autoencoder.latent_channels=4", "backbone.autoencoder.batch_size=8"]



def tiny_recipe(*dropped: str) -> list[str]:
    """TINY_DATA and LATENT for an experiment that brings its own backbone and no pre-training mixture
    (experiment=cpu_policy, the embedded default), less the overrides starting with `dropped`."""
    return [o for o in [*TINY_DATA, *LATENT] if not o.startswith(("data.mixture", "backbone=", *dropped))]


def bare(overrides: list[str]) -> list[str]:
    """`train` overrides on the base config: `~experiment` drops the embedded default's experiment
    (conf/experiment/quickstart.yaml, in conf/train.yaml's defaults), which TINY and most tests do not shrink and do
    not mean to test; overrides that name an experiment keep theirs."""
    if any(o.lstrip("+~").startswith("experiment") for o in overrides):
        return overrides
    # beside the other overrides: Hydra's command line takes them as one run of positional arguments
    values_of = {"--cfg", "-c", "--package", "-p", "--info", "-i"}
    first = next((i for i, o in enumerate(overrides)
                  if not o.startswith("-") and (i == 0 or overrides[i - 1] not in values_of)), len(overrides))
    return [*overrides[:first], "~experiment", *overrides[first:]]


def pytest_configure(config):
    """Each pytest-xdist worker gets its share of the cores, for its own torch and the processes it starts.

    Torch starts one thread per core in every process. With two workers, each starting training subprocesses
    (two ranks for the multi-process tests), 2 cores ran 4-6 busy threads, and on a host with CPU steal a
    2-step tiny run took past its 300-second limit. OMP_NUM_THREADS is inherited by every subprocess; one the
    caller set is kept.
    """
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        threads = max(1, cores // workers)
        os.environ["OMP_NUM_THREADS"] = str(threads)
        torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    """One synthetic-data cache for the whole session (VIDAR_CACHE)."""
    return tmp_path_factory.mktemp("vidar_cache")


@pytest.fixture
def compose_config(cache_dir, monkeypatch):
    """Compose a command's real config with the TINY overrides plus the test's own; `train` starts from the base
    config (`bare`) unless the test names an experiment or asks for the embedded `default`."""
    monkeypatch.setenv("VIDAR_CACHE", str(cache_dir))

    def make(*overrides: str, command: str = "train", tiny: bool = True, default: bool = False) -> DictConfig:
        overrides = [*(TINY if tiny and command == "train" else []), *overrides]
        with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
            return compose(command, overrides=overrides if default or command != "train" else bare(overrides))

    return make


@pytest.fixture
def run_cli(cache_dir):
    """Run `python -m vidar ...` in a subprocess; returns the CompletedProcess. `train` composes the base config
    (`bare`) unless an experiment is given."""

    def run(*args: str, env: dict[str, str] | None = None, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
        full_env = {**os.environ, "VIDAR_CACHE": str(cache_dir), "HYDRA_FULL_ERROR": "0", **(env or {})}
        if args and args[0] == "train":
            args = ("train", *bare(list(args[1:])))
        return subprocess.run([sys.executable, "-m", "vidar", *args], capture_output=True, text=True,
                              env=full_env, timeout=timeout, cwd=kwargs.get("cwd", ROOT))

    return run


def random_frames_and_actions(n: int = 8, seed: int = 0, size: tuple[int, int] = (48, 32)):
    """Random frames in [-1, 1] and random actions (joints in [-1, 1], grippers in [0, 1])."""
    gen = torch.Generator().manual_seed(seed)
    frames = torch.rand(n, 3, *size, generator=gen) * 2 - 1
    actions = torch.rand(n, 14, generator=gen) * 2 - 1
    actions[:, [6, 13]] = torch.rand(n, 2, generator=gen)
    return frames, actions


def overfit_idm(model, frames, actions, lr: float, max_steps: int = 150):
    """Train an IDM on fixed frames until the paper's accuracy is 1; returns (accuracy, steps, loss terms)."""
    from vidar.idm.metrics import action_metrics

    model.normalizer.fit(actions)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    accuracy, step, terms = 0.0, 0, {}
    for step in range(1, max_steps + 1):
        model.train()
        loss, terms = model.loss(model(frames), actions)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 10 == 0:
            accuracy = action_metrics(model.predict(frames), actions, (6, 13))["accuracy"].item()
            if accuracy == 1.0:
                break
    return accuracy, step, terms


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, cache_dir):
    """A tiny `target=all` run (IDM and video model, 2 steps each) on synthetic data, trained through the CLI."""
    run = tmp_path_factory.mktemp("tiny_run")
    env = {**os.environ, "VIDAR_CACHE": str(cache_dir), "HYDRA_FULL_ERROR": "0"}
    result = subprocess.run([sys.executable, "-m", "vidar", "train", *bare([*TINY, "stage=[finetune]", f"hydra.run.dir={run}"])],
                            capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return run
