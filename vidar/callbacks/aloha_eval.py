"""Evaluate the model being trained in the MuJoCo ALOHA simulator, every N steps and at the end of training.

The callback does not know what it evaluates: `policy_factory(module)` turns the LightningModule into a
`vidar.policies.Policy` (or returns None when it cannot, and the callback stays idle for that module).
`IDMReplayFactory` makes a `replay` policy from an IDM module's live model, so an IDM is judged on the
expert's own frames while it trains; `RunPolicyFactory` adds the full Vidar policy (pi = I o G) for the
video model, with the IDM of the same run (trained first by `target=all`) or of `idm_run`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import WeightAveraging

from vidar import rendering
from vidar import registry
from vidar.errors import ConfigError
from vidar.policies.base import Policy
from vidar.policies.replay import ReplayPolicy
from vidar.policies.vidar import simulator_default
from vidar.sim.evaluate import EVAL_SEED, check_task_split, evaluate_policy
from vidar.training.distributed import in_every_rank_forward, sharded

log = logging.getLogger(__name__)

PolicyFactory = Callable[[L.LightningModule], "Policy | None"]


class IDMReplayFactory:
    """`module -> ReplayPolicy(module.model)` for an IDM module (anything whose `.model` is an InverseDynamics).

    `height` x `width` is the IDM's input size (the training data's data.height / data.width); other
    modules (the video model's stages) get None, so one callbacks config serves a whole `train` run.
    """

    def __init__(self, height: int, width: int, frame_stride: int = 1, chunk: int | None = 100,
                 camera_height: int = rendering.HEIGHT, camera_width: int = rendering.WIDTH, embodiment: str = "aloha") -> None:
        self.kwargs = dict(height=height, width=width, frame_stride=frame_stride, chunk=chunk,
                           camera_height=camera_height, camera_width=camera_width, embodiment=embodiment)

    def __call__(self, module: L.LightningModule) -> Policy | None:
        from vidar.idm.base import InverseDynamics

        model = getattr(module, "model", None)
        if not isinstance(model, InverseDynamics):
            return None
        return ReplayPolicy(model, **self.kwargs)


class RunPolicyFactory(IDMReplayFactory):
    """IDM modules -> `replay`; video modules -> the Vidar policy over the live video model and a trained IDM;
    the bc baseline's module -> its own policy.

    The IDM comes from `idm_run` (a run folder), else from the run being trained (the `idm/` folder next to
    `video/`); with neither, the video model is not evaluated. `policy` holds the Vidar policy's settings
    (conf/policy/vidar.yaml's keys) and `data` the run's data node (clip rate, frame size, embodiment).
    """

    def __init__(self, data: Any, policy: Any, idm_run: str | None = None, frame_stride: int = 1,
                 chunk: int | None = 100, camera_height: int = rendering.HEIGHT, camera_width: int = rendering.WIDTH) -> None:
        super().__init__(height=data.height, width=data.width, frame_stride=frame_stride, chunk=chunk,
                         camera_height=camera_height, camera_width=camera_width,
                         embodiment=simulator_default(data.get("embodiment")))
        self.data, self.policy, self.idm_run = data, policy, idm_run
        self._idm: tuple[str, Any] | None = None

    def __call__(self, module: L.LightningModule) -> Policy | None:
        from vidar.policies.vidar import from_parts
        from vidar.video.module import VideoDiffusionModule

        from vidar.policies.bc.model import ActionChunkerModule

        if isinstance(module, ActionChunkerModule):  # target=bc: the baseline judged like the IDM, on the same seeds
            from vidar.embodiment import get_embodiment
            from vidar.policies.bc import BCPolicy

            return BCPolicy(module.model, self.data.height, self.data.width,
                            embodiment=get_embodiment(self.kwargs["embodiment"]))
        if not isinstance(module, VideoDiffusionModule):
            return super().__call__(module)
        idm = self.idm(module)
        return None if idm is None else from_parts(module, idm, self.data, self.policy, run=training_run(module))

    def idm(self, module: L.LightningModule):
        """The trained IDM to decode with (loaded once per run folder), or None when there is none yet."""
        from vidar.runs import has_idm, load_idm

        run = self.idm_run or training_run(module)
        if run is None or not has_idm(run) or not (Path(run) / "config.yaml").is_file():
            return None
        if self._idm is None or self._idm[0] != run:
            model, _ = load_idm(run, module.device)
            self._idm = (run, model)
        return self._idm[1]


def training_run(module: L.LightningModule) -> str | None:
    """The run folder a module trains in (<run>/video/<stage> is where a video stage trains), or None."""
    if module._trainer is None:
        return None
    return str(Path(module.trainer.default_root_dir).resolve().parents[1])


@contextmanager
def averaged_weights(trainer: L.Trainer, pl_module: L.LightningModule) -> Iterator[None]:
    """The module holds the averaged weights of the trainer's WeightAveraging callbacks (video.ema_decay) inside,
    its own weights after: the evaluation judges what the stage exports, before or after the average is copied
    in at the end. The callbacks' own validation hooks do the swap (Lightning validates the average so)."""
    averaging = [c for c in trainer.callbacks if isinstance(c, WeightAveraging)]
    for callback in averaging:
        callback.on_validation_epoch_start(trainer, pl_module)
    try:
        yield
    finally:
        for callback in reversed(averaging):
            callback.on_validation_epoch_end(trainer, pl_module)


def resolve_factory(factory: PolicyFactory | str) -> PolicyFactory:
    """A callable, or `package.module:name` naming one."""
    if callable(factory):
        return factory
    if isinstance(factory, str) and ":" in factory:
        try:
            return registry.import_object(factory)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"policy_factory '{factory}' cannot be imported ({type(exc).__name__}: {exc})") from exc
    raise ConfigError(f"policy_factory must be a callable or 'package.module:function', got {factory!r}")


class AlohaEvalCallback(L.Callback):
    """Run `vidar.sim.evaluate.evaluate_policy` every `every_n_steps` steps and when training ends.

    Logs `eval/success_rate` and `eval/stage_<k>` (rate of reaching reward stage k) through the trainer's
    loggers at the current global step, adds them to `trainer.callback_metrics`, and keeps results.json and
    the rollout videos under `<default_root_dir>/eval/step_XXXXXX/`. Only the global-zero process evaluates.
    `skip_stages` names stage folders (e.g. `pretrain`) whose modules are not evaluated; `idm_run` gives the
    factory the run whose IDM decodes the video model's frames. Under DDP the other ranks wait for rank 0 at a
    barrier; `episode_budget_s` x `episodes` is that evaluation's longest expected time (`wait_budget_s`), which
    `stages.build_trainer` adds to the collectives' timeout (`trainer.strategy.timeout_s: auto`).
    """

    def __init__(
        self,
        policy_factory: PolicyFactory | str,
        task: str = "transfer_cube",
        split: str = "clean",
        episodes: int = 2,
        seed: int = EVAL_SEED,
        camera_height: int = rendering.HEIGHT,
        camera_width: int = rendering.WIDTH,
        max_steps: int = 400,
        video_episodes: int = 1,
        video_stride: int = 2,
        video_view: str = "all",
        instruction: str | None = None,
        stop_on_success: bool = True,
        every_n_steps: int | None = None,
        at_train_end: bool = True,
        skip_stages: tuple[str, ...] | list[str] = (),
        idm_run: str | None = None,
        episode_budget_s: float = 3600.0,
    ) -> None:
        super().__init__()
        check_task_split(task, split)
        if every_n_steps is not None and int(every_n_steps) < 1:
            raise ConfigError(f"every_n_steps must be a positive integer or null (only at the end), "
                              f"got {every_n_steps}")
        self.policy_factory = resolve_factory(policy_factory)
        if idm_run is not None:  # the run whose IDM decodes the video model's frames (RunPolicyFactory)
            if not hasattr(self.policy_factory, "idm_run"):
                raise ConfigError(f"idm_run={idm_run} needs a policy_factory that decodes with an IDM "
                                  "(vidar.callbacks.RunPolicyFactory)")
            self.policy_factory.idm_run = str(idm_run)
        self.every_n_steps = None if every_n_steps is None else int(every_n_steps)
        if not float(episode_budget_s) > 0:
            raise ConfigError(f"episode_budget_s must be a positive number of seconds, got {episode_budget_s}")
        self.episode_budget_s = float(episode_budget_s)
        self.at_train_end = at_train_end
        self.skip_stages = tuple(skip_stages or ())
        self.settings = dict(
            task=task, split=split, episodes=int(episodes), seed=int(seed), camera_height=int(camera_height),
            camera_width=int(camera_width), max_steps=int(max_steps), video_episodes=int(video_episodes),
            video_stride=int(video_stride), video_view=video_view, instruction=instruction,
            stop_on_success=stop_on_success)
        self.history: list[dict[str, Any]] = []
        self._evaluated_step: int | None = None
        self._idle_noted = False

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        """Evaluate after every `every_n_steps`-th optimizer step."""
        if self.every_n_steps and trainer.global_step % self.every_n_steps == 0 \
                and self._evaluated_step != trainer.global_step:
            self.run(trainer, pl_module)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Evaluate the final model, unless an evaluation already saw this step."""
        if self.at_train_end and self._evaluated_step != trainer.global_step:
            self.run(trainer, pl_module)

    def run(self, trainer: L.Trainer, pl_module: L.LightningModule, epoch: int | None = None) -> dict[str, Any] | None:
        """One evaluation of the module as it is now; returns the results (None when idle or not rank 0).

        Under a sharded strategy (FSDP, ZeRO-3) every rank runs the same seeded rollouts, so that each takes
        part in the forward passes of the shards it holds; rank 0 alone writes and logs them.
        """
        if trainer.sanity_checking or Path(trainer.default_root_dir).name in self.skip_stages:
            return None
        results = None
        if trainer.is_global_zero or sharded(trainer):
            results = in_every_rank_forward(trainer, lambda: self._evaluate(trainer, pl_module, epoch))
        if trainer.world_size > 1 and not sharded(trainer):  # DDP: the others wait here, not in the next collective
            trainer.strategy.barrier("vidar_aloha_eval")
        self._evaluated_step = trainer.global_step  # on every rank, so they agree on the next evaluation
        return results if trainer.is_global_zero else None

    @property
    def wait_budget_s(self) -> float:
        """The longest the other ranks may wait for one evaluation (DDP: rank 0 evaluates alone)."""
        return self.settings["episodes"] * self.episode_budget_s

    def _evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule, epoch: int | None) -> dict[str, Any] | None:
        with averaged_weights(trainer, pl_module):
            return self._evaluate_module(trainer, pl_module, epoch)

    def _evaluate_module(self, trainer: L.Trainer, pl_module: L.LightningModule,
                         epoch: int | None) -> dict[str, Any] | None:
        epoch = trainer.current_epoch if epoch is None else epoch
        policy = self.policy_factory(pl_module)
        if policy is None:
            if not self._idle_noted:
                log.info("AlohaEvalCallback: no policy for %s; not evaluating it", type(pl_module).__name__)
                self._idle_noted = True
            return None
        out = Path(trainer.default_root_dir) / "eval" / f"step_{trainer.global_step:06d}"
        writer = trainer.is_global_zero
        was_training = pl_module.training
        pl_module.eval()
        try:
            with torch.no_grad():
                results = evaluate_policy(policy, out_dir=out if writer else None, progress=False,
                                          policy_name=type(policy).__name__, **self.settings)
        except Exception:  # noqa: BLE001 - a failed evaluation is logged; training and its checkpoints go on
            log.exception("AlohaEvalCallback: the evaluation at step %d failed; training goes on", trainer.global_step)
            return None
        finally:
            pl_module.train(was_training)
        if results["errors"]:
            log.warning("AlohaEvalCallback: %d evaluation episodes failed at step %d (first: %s); the rates are over "
                        "the %d that finished", len(results["errors"]), trainer.global_step,
                        results["errors"][0]["error"], results["episodes"])
        if not results["episodes"]:
            return None
        if not writer:
            return results
        metrics = {"eval/success_rate": results["success_rate"],
                   **{f"eval/stage_{k}": v for k, v in results["stage_rates"].items()}}
        for logger in trainer.loggers:
            logger.log_metrics({**metrics, "epoch": epoch}, step=trainer.global_step)
            logger.save()
        for key, value in metrics.items():
            trainer.callback_metrics[key] = torch.tensor(value)
        self._evaluated_step = trainer.global_step
        self.history.append({"epoch": epoch, "step": trainer.global_step, **metrics, "folder": str(out)})
        log.info("step %d: %s %s/%s success rate %.2f over %d episodes (results and videos in %s)",
                 trainer.global_step, type(policy).__name__, self.settings["task"], self.settings["split"],
                 results["success_rate"], results["episodes"], out)
        return results

    def state_dict(self) -> dict[str, Any]:
        """Evaluations so far travel in the checkpoint, so a resumed run keeps its history."""
        return {"history": self.history, "evaluated_step": self._evaluated_step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = list(state_dict.get("history", []))
        self._evaluated_step = state_dict.get("evaluated_step")
