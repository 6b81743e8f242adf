"""`python -m vidar eval`, the policy registry, the replay policy and the ALOHA evaluation callback."""

from __future__ import annotations

import json
import logging

import imageio.v3 as iio
import lightning as L  # first: triton before MuJoCo's GL (see vidar/sim/__init__.py)
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger
from omegaconf import OmegaConf
from torch.utils.data import DataLoader, TensorDataset

from vidar.builders import build_idm
from vidar.callbacks import AlohaEvalCallback, IDMReplayFactory
from vidar.commands.evaluate import evaluate
from vidar.data.episode import Episode
from vidar.errors import ConfigError, DataError, PluginError
from vidar.idm.base import IDMOutput, InverseDynamics
from vidar.idm.module import IDMModule
from vidar.policies import EpisodeContext, Policy, build_policy
from vidar.policies.frames import to_control_rate
from vidar.policies.replay import ReplayPolicy
from vidar.policies.scripted import ScriptedPolicy
from vidar.runs import identity
from vidar.sim import experts
from vidar.sim.env import CAMERAS, TASKS
from vidar.sim.evaluate import evaluate_policy
from vidar.checkpoints import WEIGHTS, save_weights

SMALL = dict(camera_height=24, camera_width=32)


def test_scripted_policy_succeeds_and_eval_writes_results_and_a_video(compose_config, tmp_path):
    cfg = compose_config("task=transfer_cube", "split=clean", "episodes=1", "camera_height=24", "camera_width=32",
                         "video_stride=10", "progress=false", command="eval")
    results = evaluate(cfg, tmp_path)
    assert results["success_rate"] == 1.0 and results["seeds"] == [100000]
    assert results["stage_rates"] == {"1": 1.0, "2": 1.0, "3": 1.0, "4": 1.0}
    assert results["max_rewards"] == [4] and results["per_episode"][0]["steps"] == 400
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["success_rate"] == 1.0 and on_disk["policy"] == "scripted" and on_disk["wall_time_s"] > 0
    assert on_disk["clipped_steps"] == [0] and on_disk["clipped_arm_steps"] == [0]
    video = tmp_path / "videos" / "episode_000_seed100000.mp4"
    assert on_disk["videos"] == [str(video)] and video.stat().st_size > 0
    frames = iio.imread(video)
    assert frames.shape == (41, 36, 32, 3)  # reset + every 10th of 400 steps; three views aggregated (3/2 h)


def test_unknown_task_or_split_is_a_config_error_listing_the_choices(compose_config, tmp_path):
    with pytest.raises(ConfigError, match="unknown task 'nope'; choose one of: transfer_cube, insertion"):
        evaluate(compose_config("task=nope", command="eval"), tmp_path)
    with pytest.raises(ConfigError, match="unknown split 'night'; choose one of: clean, unseen_background, randomized"):
        evaluate_policy(ScriptedPolicy(), "transfer_cube", split="night", episodes=1)
    with pytest.raises(PluginError, match="unknown policy 'oracle'; available: bc, remote, replay, scripted, vidar"):
        build_policy({"name": "oracle"})
    with pytest.raises(ConfigError, match="policy=replay needs policy.run"):
        build_policy(compose_config("policy=replay", command="eval").policy)


def test_cli_eval_with_an_unknown_task_exits_2_with_one_line(run_cli, tmp_path):
    result = run_cli("eval", "task=nope", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines == ["vidar eval: error: unknown task 'nope'; choose one of: transfer_cube, insertion"]


class ConstantIDM(InverseDynamics):
    """An IDM whose normalised output is the mean brightness of the frame in every dimension."""

    def __init__(self, action_dim: int = 14) -> None:
        super().__init__(action_dim)
        self.scale = torch.nn.Parameter(torch.ones(()))
        self.normalizer.fit(torch.stack([torch.zeros(action_dim), 2 * torch.ones(action_dim)]))  # mean 1, std 1

    def forward(self, frames):
        self.check_frames(frames)
        return IDMOutput(actions=self.scale * frames.mean(dim=(1, 2, 3))[:, None].expand(-1, self.action_dim))


def fake_recorder(calls: list[dict]):
    def record(task, seed, split="clean", height=120, width=160, frame_stride=1, instruction=None):
        calls.append(dict(task=task, seed=seed, split=split, height=height, width=width, frame_stride=frame_stride))
        levels = np.array([0, 255, 0], dtype=np.uint8)  # black, white, black frames
        views = {c: np.broadcast_to(levels[:, None, None, None], (3, height, width, 3)).copy() for c in CAMERAS}
        zeros = np.zeros((3, 14), dtype=np.float32)
        return Episode(views, zeros, zeros, TASKS[task], fps=50.0 / frame_stride), True

    return record


def test_replay_policy_runs_the_idm_on_the_expert_frames_interpolated_to_50_hz(monkeypatch):
    calls: list[dict] = []
    monkeypatch.setattr(experts, "record_expert_episode", fake_recorder(calls))
    policy = ReplayPolicy(ConstantIDM(), height=36, width=32, frame_stride=5, chunk=None, camera_height=24,
                          camera_width=32)
    assert isinstance(policy, Policy)
    policy.reset(EpisodeContext("insertion", 7, "randomized", TASKS["insertion"]))
    assert calls == [dict(task="insertion", seed=7, split="randomized", height=24, width=32, frame_stride=5)]
    plan = policy.act(None, TASKS["insertion"])
    # frames black, white, black -> z = -1, 1, -1 -> actions 0, 2, 0, linear in between, 11 steps at 50 Hz
    expected = np.array([0, 0.4, 0.8, 1.2, 1.6, 2.0, 1.6, 1.2, 0.8, 0.4, 0.0], dtype=np.float32)
    assert plan.shape == (11, 14)
    np.testing.assert_allclose(plan[:, 3], expected, atol=1e-5)
    assert policy.imagined_frames().shape == (15, 36, 32, 3)
    np.testing.assert_allclose(policy.act(None, "")[0], plan[-1])  # past the end the last action is held
    np.testing.assert_allclose(to_control_rate(np.eye(2, dtype=np.float32), np.array([0, 0.04])),
                               [[1, 0], [0.5, 0.5], [0, 1]])


def test_a_forked_replay_policy_shares_its_idm_and_keeps_its_own_plan():
    policy = ReplayPolicy(ConstantIDM(), height=36, width=32, **SMALL)
    other = policy.fork()
    assert other.model is policy.model and other._plan is not policy._plan and len(other.imagined_frames()) == 0


def test_replay_policy_loads_the_idm_of_a_training_run(compose_config, tmp_path):
    cfg = compose_config()
    model = build_idm(cfg.idm, "aloha")
    model.normalizer.fit(torch.randn(8, 14))
    (tmp_path / "idm").mkdir()
    save_weights(IDMModule(model), tmp_path / "idm" / WEIGHTS, identity(cfg.idm))
    OmegaConf.save(cfg, tmp_path / "config.yaml")
    node = compose_config("policy=replay", f"policy.run={tmp_path}", "policy.device=cpu", command="eval").policy
    policy = build_policy(node)
    assert isinstance(policy, ReplayPolicy) and (policy.height, policy.width) == (cfg.data.height, cfg.data.width)
    loaded = policy.model.state_dict()
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded[key], value)


class TinyModule(L.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


class ImaginingScripted(ScriptedPolicy):
    """The expert, claiming to have imagined white frames (as pi = I o G will, through `imagined_frames`)."""

    def imagined_frames(self):
        return np.full((400, 12, 16, 3), 255, dtype=np.uint8)


def test_callback_logs_the_success_rate_and_keeps_videos_during_a_fit(tmp_path):
    seen = []

    def factory(module):
        seen.append(type(module).__name__)
        return ImaginingScripted(chunk=200)

    callback = AlohaEvalCallback(factory, task="transfer_cube", episodes=1, every_n_steps=2, video_episodes=1,
                                 video_stride=50, stop_on_success=True, **SMALL)
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=CSVLogger(tmp_path, name=""), callbacks=[callback],
                        enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False,
                        default_root_dir=tmp_path, log_every_n_steps=1)
    trainer.fit(TinyModule(), DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=2))
    assert seen == ["TinyModule"]  # once at step 2; the end of training is the same step
    assert float(trainer.callback_metrics["eval/success_rate"]) == 1.0
    metrics = (tmp_path / "version_0" / "metrics.csv").read_text()
    assert "eval/success_rate" in metrics and "eval/stage_4" in metrics
    folder = tmp_path / "eval" / "step_000002"
    assert json.loads((folder / "results.json").read_text())["success_rate"] == 1.0
    frames = iio.imread(next((folder / "videos").glob("*.mp4")))
    # executed views aggregated (36 x 32), a 2-pixel gap, the imagined frame scaled to the same height (36 x 48)
    assert frames.shape[1:] == (36, 82, 3) and frames[:, :, 40:].mean() > 240


def test_callback_stays_idle_for_a_module_its_factory_has_no_policy_for(tmp_path):
    callback = AlohaEvalCallback(IDMReplayFactory(height=36, width=32), episodes=1, **SMALL)
    trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=False, callbacks=[callback], enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, default_root_dir=tmp_path)
    trainer.fit(TinyModule(), DataLoader(TensorDataset(torch.randn(2, 2)), batch_size=2))
    assert callback.history == [] and not (tmp_path / "eval").exists()


def test_a_stage_named_in_skip_stages_is_not_evaluated(tmp_path):
    seen = []
    callback = AlohaEvalCallback(lambda module: seen.append(module) or ImaginingScripted(chunk=200), episodes=1,
                                 skip_stages=["pretrain", "idm"], **SMALL)
    for stage, evaluated in (("idm", False), ("finetune", True)):
        trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=False, callbacks=[callback], enable_progress_bar=False,
                            enable_model_summary=False, enable_checkpointing=False, default_root_dir=tmp_path / stage)
        trainer.fit(TinyModule(), DataLoader(TensorDataset(torch.randn(2, 2)), batch_size=2))
        assert (tmp_path / stage / "eval").is_dir() == evaluated
    assert len(seen) == 1 and len(callback.history) == 1  # the finetune stage's closing evaluation only


class BrokenPolicy(ScriptedPolicy):
    def act(self, observation, instruction):
        return np.zeros((3, 13))


def test_a_policy_returning_malformed_actions_is_a_clear_error():
    with pytest.raises(DataError, match=r"broken.act\(\) must return actions \[n, 14\], got shape \(3, 13\)"):
        evaluate_policy(BrokenPolicy(), "transfer_cube", episodes=1, progress=False, policy_name="broken", **SMALL)


def test_idm_replay_factory_gives_a_policy_for_idm_modules_only():
    factory = IDMReplayFactory(height=36, width=32)
    assert factory(TinyModule()) is None
    policy = factory(IDMModule(ConstantIDM()))
    assert isinstance(policy, ReplayPolicy) and policy.model.__class__ is ConstantIDM


def test_the_progress_bar_counts_the_stage_s_steps_across_epochs(tmp_path):
    from vidar.callbacks.progress import StepProgressBar

    bar = StepProgressBar()
    trainer = L.Trainer(max_steps=6, accelerator="cpu", logger=False, callbacks=[bar], enable_model_summary=False,
                        enable_checkpointing=False, default_root_dir=tmp_path / "finetune")
    trainer.fit(TinyModule(), DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=2))  # 2 steps an epoch
    assert trainer.current_epoch == 3 and bar.train_progress_bar.n == 6 and bar.train_progress_bar.total == 6
    assert bar.train_progress_bar.desc.startswith("finetune step")


class CrashingPolicy(ScriptedPolicy):
    """The scripted expert, except on the seeds in `crash_on`, where act() raises (a policy's own bug)."""

    crash_on: set[int] = set()

    def reset(self, context: EpisodeContext) -> None:
        super().reset(context)
        self.seed = context.seed

    def act(self, observation, instruction):
        if self.seed in CrashingPolicy.crash_on:
            raise RuntimeError(f"exploded on seed {self.seed}")
        return super().act(observation, instruction)


def crashing_policy(node):
    """A factory for `policy.name=test_sim_eval:crashing_policy`."""
    return CrashingPolicy(chunk=20)


def test_an_episode_that_raises_is_recorded_the_rest_go_on_and_a_rerun_runs_only_what_is_missing(tmp_path):
    settings = dict(task="transfer_cube", episodes=3, seed=7, max_steps=20, progress=False, policy_name="crashing",
                    video_episodes=0, **SMALL)
    CrashingPolicy.crash_on = {8}
    first = evaluate_policy(CrashingPolicy(chunk=20), out_dir=tmp_path, **settings)
    assert [r["seed"] for r in first["per_episode"]] == [7, 9] and first["episodes"] == 2
    assert first["errors"] == [{"seed": 8, "error": "RuntimeError: exploded on seed 8"}]
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads((tmp_path / "results.json").read_text())["episodes"] == 2
    CrashingPolicy.crash_on = set()
    old = json.loads(lines[0])  # seed 7's episode as journalled before arm-joint clipping was counted apart
    del old["clipped_arm_steps"]
    (tmp_path / "episodes.jsonl").write_text("\n".join([json.dumps(old), *lines[1:]]) + "\n")
    calls = []
    original = ScriptedPolicy.reset

    def counting(self, context):
        calls.append(context.seed)
        original(self, context)

    ScriptedPolicy.reset = counting
    try:
        again = evaluate_policy(CrashingPolicy(chunk=20), out_dir=tmp_path, **settings)
    finally:
        ScriptedPolicy.reset = original
    assert calls == [8]  # only the failed episode runs again
    assert [r["seed"] for r in again["per_episode"]] == [7, 8, 9] and again["errors"] == [] and again["resumed_episodes"] == 2
    assert again["clipped_arm_steps"] == [None, 0, 0] and again["clipped_steps"] == [0, 0, 0]
    with pytest.raises(ConfigError, match="holds episodes of another evaluation"):
        evaluate_policy(CrashingPolicy(chunk=20), out_dir=tmp_path, **{**settings, "max_steps": 30})


def test_eval_exits_non_zero_naming_the_failed_episodes_and_keeps_the_finished(compose_config, tmp_path):
    from vidar.commands.evaluate import EvaluationError

    cfg = compose_config("episodes=2", "seed=3", "max_steps=20", "camera_height=24", "camera_width=32",
                         "video_episodes=0", "progress=false", "policy.name=test_sim_eval:crashing_policy",
                         command="eval")
    CrashingPolicy.crash_on = {4}
    try:
        with pytest.raises(EvaluationError, match=r"1 of 2 episodes failed \(seeds 4; first: RuntimeError"):
            evaluate(cfg, tmp_path)
    finally:
        CrashingPolicy.crash_on = set()
    assert json.loads((tmp_path / "results.json").read_text())["episodes"] == 1


def test_a_failed_evaluation_is_logged_and_training_goes_on_to_its_checkpoint(tmp_path, caplog):
    from lightning.pytorch.callbacks import ModelCheckpoint

    callback = AlohaEvalCallback(lambda module: BrokenPolicy(chunk=20), task="transfer_cube", episodes=1,
                                 every_n_steps=1, max_steps=20, video_episodes=0, **SMALL)
    checkpoint = ModelCheckpoint(dirpath=tmp_path / "checkpoints", every_n_train_steps=2, save_last=True, save_top_k=0)
    trainer = L.Trainer(max_steps=2, accelerator="cpu", logger=False, callbacks=[callback, checkpoint],
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=tmp_path)
    with caplog.at_level(logging.ERROR):
        trainer.fit(TinyModule(), DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=2))
    assert trainer.global_step == 2 and (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert "the evaluation at step 1 failed; training goes on" in caplog.text
