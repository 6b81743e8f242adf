"""Policies that act in the simulator: the protocol, and the built-ins chosen with `policy=NAME`.

A policy is reset at the start of every episode with an `EpisodeContext` and then asked, again and
again, for a chunk of actions: `act(observation, instruction)` returns float [n, 14] absolute joint
positions (ALOHA layout, grippers 0 closed .. 1 open) that the evaluator executes open-loop, one
per 50 Hz simulator step, before it calls `act` again with the observation reached. An empty chunk
ends the episode. A policy whose actions come from imagined video (pi = I o G) may also define
`imagined_frames()`; the evaluator then writes its imagined frames beside the executed ones.

Built-ins (`POLICIES`):
- `scripted`: ACT's scripted expert for the episode's seed, open-loop.
- `replay`: the expert's rendered frames, fed to a trained inverse dynamics model; executes the
  IDM's actions, so the IDM alone is judged on perfect "imagined" video.

A factory takes the policy's Hydra node (`conf/policy/<name>.yaml`) and returns a `Policy`; a
node's `name` may also be `package.module:function`, a factory of another package.
"""

from __future__ import annotations

import importlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from vidar.errors import ConfigError, DataError

if TYPE_CHECKING:  # the simulator imports MuJoCo; keep `import vidar.policy` light
    from vidar.idm.base import InverseDynamics
    from vidar.sim.env import Observation

log = logging.getLogger(__name__)

ACTION_DIM = 14
SIM_FPS = 50.0


@dataclass(frozen=True)
class EpisodeContext:
    """What a policy is told at the start of an episode."""

    task: str
    seed: int
    split: str = "clean"
    instruction: str = ""


@runtime_checkable
class Policy(Protocol):
    """Anything with `reset` and `act`; optionally `imagined_frames` (see the module docstring)."""

    def reset(self, context: EpisodeContext) -> None:
        """Start a new episode (scene seed, split, task and instruction in `context`)."""

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next chunk of absolute joint actions, float [n, 14], executed open-loop; n = 0 ends the episode."""


PolicyFactory = Callable[[DictConfig], Policy]


class ChunkedPlan:
    """A precomputed open-loop plan [T, 14] handed out `chunk` rows at a time (the rest when chunk is None)."""

    def __init__(self, chunk: int | None = None) -> None:
        if chunk is not None and int(chunk) < 1:
            raise ConfigError(f"policy.chunk must be a positive number of steps or null, got {chunk}")
        self.chunk = None if chunk is None else int(chunk)
        self.plan = np.zeros((0, ACTION_DIM), dtype=np.float32)
        self.cursor = 0

    def start(self, plan: np.ndarray) -> None:
        """Begin handing out `plan` from its first row."""
        self.plan = np.asarray(plan, dtype=np.float32)
        self.cursor = 0

    def next_chunk(self) -> np.ndarray:
        """The next rows of the plan; after its end, its last row held (the arm stays where it is)."""
        if len(self.plan) == 0:
            raise ConfigError("the policy was asked to act before reset(); call reset(EpisodeContext(...)) first")
        n = self.chunk or max(len(self.plan) - self.cursor, 1)
        rows = self.plan[self.cursor:self.cursor + n]
        if len(rows) < n:
            rows = np.concatenate([rows, np.repeat(self.plan[-1:], n - len(rows), axis=0)])
        self.cursor += n
        return rows


class ScriptedPolicy:
    """ACT's scripted expert for the episode's task and seed (vidar.sim.experts), executed open-loop."""

    def __init__(self, chunk: int | None = 100) -> None:
        self._plan = ChunkedPlan(chunk)

    def reset(self, context: EpisodeContext) -> None:
        """Plan the expert's joint trajectory for this scene."""
        from vidar.sim.experts import expert_joint_trajectory

        self._plan.start(expert_joint_trajectory(context.task, context.seed))

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next `chunk` steps of the expert's trajectory."""
        return self._plan.next_chunk()


class ReplayPolicy:
    """Judge an IDM alone: the expert's recorded frames stand in for imagined video, the IDM's actions run.

    At reset the expert episode of the context's seed is recorded (cameras rendered at `camera_height`
    x `camera_width`, every `frame_stride`-th step kept, i.e. at 50/frame_stride Hz), its views are
    aggregated into Vidar's unified observation at `height` x `width` (the IDM's input size), and the IDM
    predicts one action per frame. Between frames recorded at a lower rate than 50 Hz the actions are
    interpolated linearly, so one action runs per simulator step. `imagined_frames()` returns the
    recorded frames, held between their steps.
    """

    def __init__(
        self,
        model: InverseDynamics,
        height: int,
        width: int,
        frame_stride: int = 1,
        chunk: int | None = 100,
        camera_height: int | None = None,
        camera_width: int | None = None,
        embodiment: str = "aloha",
        batch_size: int = 64,
        precision: str = "32",
    ) -> None:
        from vidar.data.embodiment import get_embodiment
        from vidar.data.observation import layout
        from vidar.idm.base import PRECISIONS

        if int(frame_stride) < 1:
            raise ConfigError(f"policy.frame_stride must be a positive integer, got {frame_stride}")
        self.model = model
        self.spec = get_embodiment(embodiment)
        self.height, self.width = int(height), int(width)
        top = layout(self.spec, self.height, self.width)[self.spec.camera_names[0]]  # checks the size fits
        self.camera_height = int(camera_height or top[1] - top[0])
        self.camera_width = int(camera_width or top[3] - top[2])
        self.frame_stride = int(frame_stride)
        self.batch_size = int(batch_size)
        if precision not in PRECISIONS:
            raise ConfigError(f"policy.precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.precision = precision
        self._plan = ChunkedPlan(chunk)
        self._frames = np.zeros((0, self.height, self.width, 3), dtype=np.uint8)

    def reset(self, context: EpisodeContext) -> None:
        """Record the expert's episode for this seed, and turn its frames into a 50 Hz action plan."""
        from vidar.data.observation import aggregate
        from vidar.sim.experts import record_expert_episode

        episode, success = record_expert_episode(
            context.task, context.seed, split=context.split, height=self.camera_height, width=self.camera_width,
            frame_stride=self.frame_stride, instruction=context.instruction or None,
        )
        if not success:
            log.warning("the expert itself fails on %s seed %d; replaying its frames anyway",
                        context.task, context.seed)
        self._frames = aggregate(episode.views, self.spec, self.height, self.width)
        actions = self.predict(self._frames)
        self._plan.start(upsample_actions(actions, self.frame_stride))

    @torch.no_grad()
    def predict(self, frames: np.ndarray) -> np.ndarray:
        """The IDM's real-unit actions float32 [T, 14] for aggregated uint8 frames [T, H, W, 3]."""
        parameter = next(self.model.parameters(), None)
        device = parameter.device if parameter is not None else torch.device("cpu")
        out = []
        for start in range(0, len(frames), self.batch_size):
            x = torch.from_numpy(np.ascontiguousarray(frames[start:start + self.batch_size]))
            x = x.to(device).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
            out.append(self.model.predict(x, self.precision).cpu())
        return torch.cat(out).numpy().astype(np.float32)

    def act(self, observation: Observation, instruction: str) -> np.ndarray:
        """The next `chunk` steps of the IDM's plan."""
        return self._plan.next_chunk()

    def imagined_frames(self) -> np.ndarray:
        """The replayed frames, one per simulator step (each recorded frame held for frame_stride steps)."""
        return np.repeat(self._frames, self.frame_stride, axis=0)


def upsample_actions(actions: np.ndarray, stride: int) -> np.ndarray:
    """Actions at 50/stride Hz [T, A] -> 50 Hz [(T-1)*stride + 1, A], linear between consecutive frames."""
    actions = np.asarray(actions, dtype=np.float32)
    if stride == 1 or len(actions) < 2:
        return actions
    steps = np.arange((len(actions) - 1) * stride + 1) / stride
    base = np.minimum(steps.astype(np.int64), len(actions) - 2)
    frac = (steps - base)[:, None].astype(np.float32)
    return (1 - frac) * actions[base] + frac * actions[base + 1]


def load_run_idm(run: str | Path, device: str | torch.device = "cpu") -> tuple[InverseDynamics, DictConfig]:
    """The trained IDM of a `python -m vidar train` run folder (its idm/weights.safetensors) and the run's config."""
    from vidar import builders
    from vidar.commands.train import identity
    from vidar.data.embodiment import get_embodiment
    from vidar.idm.module import IDMModule
    from vidar.stages import WEIGHTS, load_weights, read_run_config

    run = Path(str(run)).expanduser()
    train_cfg = read_run_config(run, "policy.run")
    weights = run / "idm" / WEIGHTS
    if not weights.is_file():
        raise ConfigError(f"{weights} does not exist; train the IDM first: python -m vidar train target=idm "
                          f"hydra.run.dir={run}")
    model = builders.build_idm(train_cfg.idm)
    module = IDMModule(model, gripper_indices=get_embodiment(train_cfg.data.embodiment).gripper_indices)
    load_weights(module, weights, identity(train_cfg.idm))
    model.to(torch.device(device)).eval()
    return model, train_cfg


def resolve_device(name: str | None) -> torch.device:
    """`auto` (or null): cuda when available, else cpu."""
    if name in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _scripted(node: DictConfig) -> Policy:
    return ScriptedPolicy(chunk=node.get("chunk", 100))


def _replay(node: DictConfig) -> Policy:
    if not node.get("run"):
        raise ConfigError("policy=replay needs policy.run=RUN, the folder of a training run with "
                          "idm/weights.safetensors")
    model, train_cfg = load_run_idm(node.run, resolve_device(node.get("device")))
    return ReplayPolicy(
        model, height=node.get("height") or train_cfg.data.height, width=node.get("width") or train_cfg.data.width,
        frame_stride=node.get("frame_stride", 1), chunk=node.get("chunk", 100),
        camera_height=node.get("camera_height"), camera_width=node.get("camera_width"),
        embodiment=train_cfg.data.embodiment, precision=str(node.get("precision", "32")),
    )


POLICIES: dict[str, PolicyFactory] = {"scripted": _scripted, "replay": _replay}


def build_policy(node: DictConfig | dict | str) -> Policy:
    """The policy that `node` names (`name`, plus the factory's own keys); a bare string is a name."""
    if isinstance(node, str):
        node = {"name": node}
    if not OmegaConf.is_config(node):
        node = OmegaConf.create(node)
    name = node.get("name")
    if name is None:
        raise ConfigError(f"the policy config has no `name`; choose one of: {', '.join(POLICIES)}")
    name = str(name)
    if name in POLICIES:
        factory = POLICIES[name]
    elif ":" in name:
        factory = _import_factory(name)
    else:
        raise ConfigError(f"unknown policy '{name}'; choose one of: {', '.join(POLICIES)} "
                          "(or package.module:factory)")
    policy = factory(node)
    if not isinstance(policy, Policy):
        raise ConfigError(f"policy '{name}' built a {type(policy).__name__}, which has no reset()/act()")
    return policy


def _import_factory(path: str) -> PolicyFactory:
    module_name, _, attr = path.partition(":")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"policy '{path}': cannot import the factory ({type(exc).__name__}: {exc})") from exc


def check_chunk(chunk: Any, source: str = "policy") -> np.ndarray:
    """A policy's chunk as float64 [n, 14]; anything else is a DataError naming the policy."""
    try:
        array = np.asarray(chunk, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{source}.act() returned {type(chunk).__name__}, not an array of actions: {exc}") from exc
    if array.size == 0:
        return np.zeros((0, ACTION_DIM))
    if array.ndim == 1 and array.shape[0] == ACTION_DIM:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != ACTION_DIM:
        raise DataError(f"{source}.act() must return actions [n, {ACTION_DIM}], got shape {array.shape}")
    if not np.isfinite(array).all():
        raise DataError(f"{source}.act() returned NaN or inf actions (rows "
                        f"{json.dumps(np.nonzero(~np.isfinite(array).all(1))[0][:5].tolist())})")
    return array
