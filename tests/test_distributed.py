"""Trainer presets past one device (trainer=ddp|fsdp|deepspeed) and the SLURM launcher preset."""

import hashlib
import importlib.util
import json
import os
import time
from pathlib import Path

import lightning as L
from lightning.pytorch.strategies import FSDPStrategy
import pytest
import torch
from hydra import compose, initialize_config_dir

from vidar import builders, stages
from vidar.errors import ConfigError
from vidar.paths import config_dir
from vidar.training.distributed import build_strategy

TESTS = Path(__file__).resolve().parent
# A hang guard for a command that starts two processes, not a speed check: two ranks share 2 cores with the other
# pytest-xdist worker, and the FSDP run with the simulator evaluation took 137 s a command on average beside a training
# job, but a slow host passed 300 s.
TWO_PROCESSES_S = 600


class RankWeights(L.Callback):
    """Test-only callback (added with +callbacks.rank_weights...): each rank writes its parameters' digests."""

    def __init__(self, folder: str):
        self.folder = Path(folder)

    @staticmethod
    def digests(module) -> dict[str, str]:
        return {name: hashlib.sha256(p.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
                for name, p in module.named_parameters()}

    def on_train_start(self, trainer, pl_module):
        self.before = self.digests(pl_module)

    def on_train_end(self, trainer, pl_module):
        record = {"world_size": trainer.world_size, "before": self.before, "after": self.digests(pl_module)}
        (self.folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))


def test_two_process_ddp_on_cpu_trains_through_the_cli_and_the_ranks_agree(run_cli, tmp_path):
    from conftest import TINY

    digests = tmp_path / "digests"
    digests.mkdir()
    result = run_cli(
        "train", *TINY, "target=video", "stage=[finetune]", "trainer=ddp", "trainer.accelerator=cpu",
        "trainer.devices=2", "trainer.precision=32-true", "trainer.strategy.process_group_backend=gloo",
        "+callbacks.rank_weights._target_=test_distributed.RankWeights", f"+callbacks.rank_weights.folder={digests}",
        # the cool-down reads the stage's clock each step: rank 0's, broadcast, so that the ranks step at one rate
        "stage.finetune.lr_decay=cooldown", "stage.finetune.max_minutes=30",
        f"hydra.run.dir={tmp_path / 'run'}", timeout=TWO_PROCESSES_S,
        env={"PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH")]))},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((digests / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert ranks[0]["after"] == ranks[1]["after"]  # gradients were averaged: one model on both ranks
    changed = [k for k, v in ranks[0]["after"].items() if v != ranks[0]["before"][k]]
    assert "backbone.final.weight" in changed  # zero-initialised, so it moved only if a step was taken
    assert json.loads((tmp_path / "run/video/finetune/stage.json").read_text())["global_step"] == 2


def wrapped(policy) -> set[str]:
    """The module classes a torch ModuleWrapPolicy wraps."""
    return {cls.__name__ for cls in policy._module_classes}


def test_fsdp_preset_wraps_the_blocks_each_backbone_names(compose_config):
    cfg = compose_config("trainer=fsdp", "trainer.strategy.activation_checkpointing_policy=no_split_modules")
    assert cfg.trainer.accelerator == "gpu" and cfg.trainer.strategy.sharding_strategy == "FULL_SHARD"
    strategy = build_strategy(builders.plain(cfg.trainer.strategy), builders.build_backbone(cfg.backbone))
    assert type(strategy).__name__ == "FSDPStrategy"
    assert wrapped(strategy.kwargs["auto_wrap_policy"]) == {"DiTBlock"}
    assert wrapped(strategy._activation_checkpointing_kwargs["auto_wrap_policy"]) == {"DiTBlock"}

    cfg = compose_config("trainer=fsdp", "backbone=wan22", "backbone.preset=tiny",
                         "trainer.strategy.sharding_strategy=HYBRID_SHARD", tiny=False)
    strategy = build_strategy(builders.plain(cfg.trainer.strategy), builders.build_backbone(cfg.backbone))
    assert wrapped(strategy.kwargs["auto_wrap_policy"]) == {"WanTransformerBlock", "UMT5Block"}  # the DiT's blocks and the text encoder's
    assert strategy.sharding_strategy.name == "HYBRID_SHARD"
    assert not strategy._activation_checkpointing_kwargs  # off unless asked for

    # a model without blocks (the ResNet IDM) is one FSDP unit rather than an error
    cfg = compose_config("trainer=fsdp")
    strategy = build_strategy(builders.plain(cfg.trainer.strategy), builders.build_idm(cfg.idm, "aloha"))
    assert "auto_wrap_policy" not in strategy.kwargs


@pytest.mark.skipif(importlib.util.find_spec("deepspeed") is not None, reason="deepspeed is installed")
def test_deepspeed_preset_without_deepspeed_is_a_one_line_error(run_cli, compose_config):
    cfg = compose_config("trainer=deepspeed")
    assert cfg.trainer.strategy.stage == 2
    result = run_cli("train", "trainer=deepspeed", "trainer.strategy.stage=3")
    assert result.returncode == 2 and result.stderr.strip().count("\n") == 0, result.stderr[-2000:]
    assert 'pip install "vidar[deepspeed]"' in result.stderr and "Traceback" not in result.stderr


def test_slurm_launcher_preset_runs_one_task_per_device_on_every_node():
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        cfg = compose("train", overrides=["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4",
                                          "trainer.num_nodes=2", "hydra.launcher.partition=gpu"],
                      return_hydra_config=True)
        plain_cpu = compose("train", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher.tasks_per_node == cfg.trainer.devices == 4 and launcher.gpus_per_node == 4
    assert launcher.nodes == 2 and launcher.partition == "gpu"
    assert plain_cpu.hydra.launcher.nodes == 1 and plain_cpu.hydra.launcher.tasks_per_node == 1  # no num_nodes


def test_launcher_choice_is_checked_on_the_command_line(run_cli):
    assert run_cli("train", "hydra/launcher=slurm", "--help").returncode == 0
    assert run_cli("train", "hydra/launcher=basic", "--help").returncode == 0  # Hydra's own still pass
    result = run_cli("train", "hydra/launcher=nope")
    assert result.returncode == 2 and result.stderr.strip().count("\n") == 0
    assert "unknown hydra/launcher 'nope'" in result.stderr and "slurm" in result.stderr


def test_two_job_multirun_through_the_local_submitit_launcher(run_cli, tmp_path):
    from conftest import TINY

    result = run_cli("train", "-m", *TINY, "hydra/launcher=local", "target=video", "stage=[finetune]",
                     "video.timestep_shift=1.0,3.0", f"hydra.sweep.dir={tmp_path}", timeout=TWO_PROCESSES_S)
    assert result.returncode == 0, result.stderr[-3000:]
    for job, shift in (("0", "1.0"), ("1", "3.0")):
        assert json.loads((tmp_path / job / "video/finetune/stage.json").read_text())["global_step"] == 2
        assert f"timestep_shift: {shift}" in (tmp_path / job / "config.yaml").read_text()
    # the jobs went through submitit, their logs in the one folder made before they started (no race)
    logs = sorted(p.name for p in (tmp_path / ".submitit").glob("*_0_log.out"))
    assert len(logs) == 2, sorted((tmp_path / ".submitit").iterdir())


class CPUFSDPStrategy(FSDPStrategy):
    """Lightning's FSDPStrategy on CPUs with gloo, for these tests: Lightning and torch both insist on a GPU."""

    def _setup_model(self, model):
        from unittest import mock

        import torch
        from torch.distributed.fsdp import FullyShardedDataParallel

        original = FullyShardedDataParallel.__init__

        def on_cpu(fsdp, *args, device_id=None, **kwargs):
            original(fsdp, *args, device_id=torch.device("cpu") if device_id is None else device_id, **kwargs)

        with mock.patch.object(FullyShardedDataParallel, "__init__", on_cpu):
            return super()._setup_model(model)


CPU_FSDP = ["trainer=fsdp", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.precision=32-true",
            "trainer.strategy.process_group_backend=gloo", "trainer.strategy._target_=test_distributed.CPUFSDPStrategy"]
TESTS_ON_PATH = {"PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH")]))}


def test_fsdp_with_validation_samples_and_the_sim_evaluation_finishes_with_the_same_sample_each_run(run_cli, tmp_path):
    """Validation sampling and the simulator evaluation run forward passes of sharded blocks: every rank must join."""
    from conftest import TINY

    small = ["callbacks=sim_eval", "callbacks.aloha_eval.episodes=1", "callbacks.aloha_eval.max_steps=20",
             "callbacks.aloha_eval.camera_height=24", "callbacks.aloha_eval.camera_width=32",
             "callbacks.aloha_eval.policy_factory.policy.candidates=2", "callbacks.aloha_eval.policy_factory.policy.steps=1",
             "trainer.val_check_interval=2"]  # both video stages: the second starts from a fresh, unsharded model
    idm = run_cli("train", *TINY, *small, *CPU_FSDP, "target=idm", f"hydra.run.dir={tmp_path / 'idm'}",
                  timeout=TWO_PROCESSES_S, env=TESTS_ON_PATH)
    assert idm.returncode == 0, idm.stderr[-3000:]
    assert "ReplayPolicy on transfer_cube/clean" in idm.stdout and (tmp_path / "idm/idm/metrics.json").is_file()
    for run in ("a", "b"):
        video = run_cli("train", *TINY, *small, *CPU_FSDP, "target=video", f"callbacks.aloha_eval.idm_run={tmp_path / 'idm'}",
                        f"hydra.run.dir={tmp_path / run}", timeout=TWO_PROCESSES_S, env=TESTS_ON_PATH)
        assert video.returncode == 0, video.stderr[-3000:]
        assert "VidarPolicy on transfer_cube/clean" in video.stdout
    samples = [sorted((tmp_path / run / "video/finetune/samples").glob("*.png")) for run in ("a", "b")]
    assert samples[0] and [p.name for p in samples[0]] == [p.name for p in samples[1]]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(*samples))
    assert json.loads(next((tmp_path / "b/video/finetune/eval").glob("step_*/results.json")).read_text())["episodes"] == 1


def test_a_stage_resumes_from_an_fsdp_sharded_checkpoint_folder(run_cli, tmp_path):
    from conftest import TINY

    args = [*TINY, *CPU_FSDP, "target=video", "stage=[finetune]", "trainer.strategy.state_dict_type=sharded",
            "callbacks.checkpoint.every_n_train_steps=1", "trainer.limit_val_batches=0", f"hydra.run.dir={tmp_path}"]
    first = run_cli("train", *args, timeout=TWO_PROCESSES_S, env=TESTS_ON_PATH)
    assert first.returncode == 0, first.stderr[-3000:]
    stage = tmp_path / "video/finetune"
    assert (stage / "checkpoints/last.ckpt").is_dir() and (stage / "checkpoints/last.ckpt/meta.pt").is_file()
    from safetensors.torch import load_file

    from vidar.runs import load_video

    saved = load_file(stage / "weights.safetensors")
    (stage / "weights.safetensors").unlink()  # as if the stage had been stopped after step 2
    module, _ = load_video(tmp_path, device="cpu")  # a run still training loads from the sharded folder
    loaded = module.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in saved.items()) and set(saved) <= set(loaded)
    (stage / "stage.json").unlink()
    resumed = run_cli("train", *args, "trainer.max_steps=4", timeout=TWO_PROCESSES_S, env=TESTS_ON_PATH)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads((stage / "stage.json").read_text())
    assert summary["resumed_from_step"] == 2 and summary["global_step"] == 4


def _rank_encodes(rank: int, port: int, folder: str, prompts: list[str], counts) -> None:
    """One rank of the encoding-cache test: an encoder that, like a sharded block, needs every rank in each call."""
    from datetime import timedelta

    import torch
    import torch.distributed as dist

    from vidar.backbones.base import TextCondition
    from vidar.video.cache import EncodingCache

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2,
                            timeout=timedelta(seconds=20))

    class Gathering(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.weight = torch.nn.Parameter(torch.zeros(1))

        def encode_text(self, batch):
            dist.all_reduce(torch.zeros(1))  # an FSDP unit's all-gather: blocks until every rank calls it
            counts[rank] += 1
            return TextCondition(torch.ones(len(batch), 3, 4), torch.ones(len(batch), 3, dtype=torch.bool))

    def most(calls: int) -> int:
        value = torch.tensor([calls])
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return int(value)

    cache = EncodingCache(folder, key=f"rank{rank}")
    text = cache.text(Gathering(), prompts, agree=most)
    assert text.tokens.shape == (len(prompts), 3, 4)
    dist.destroy_process_group()


def test_ranks_with_different_prompts_make_the_same_number_of_encoder_calls(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    counts = mp.get_context("spawn").Array("i", 2)
    prompts = [["pick the cube", "place the cube", "pick the cube", "open the gripper"], ["pick the cube"]]
    context = mp.start_processes(_run_rank, args=(port, str(tmp_path), prompts, counts), nprocs=2, join=False,
                                 start_method="spawn")
    deadline = time.monotonic() + 120  # a rank stuck in a collective fails at gloo's 20 s timeout instead
    while not context.join(timeout=10):  # True once every rank exited cleanly; raises if one failed
        assert time.monotonic() < deadline, "the ranks did not finish"
    assert list(counts) == [3, 3]  # rank 1 knew one prompt and made two throwaway calls to keep step


def _run_rank(rank, port, folder, prompts, counts):
    _rank_encodes(rank, port, folder, prompts[rank], counts)


def test_ddp_collectives_wait_as_long_as_the_simulator_evaluation_may_take(compose_config, tmp_path):
    import datetime

    cfg = compose_config("trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "callbacks=sim_eval",
                         "callbacks.aloha_eval.episodes=3", "callbacks.aloha_eval.episode_budget_s=600")
    trainer = stages.build_trainer(cfg, tmp_path / "stage", max_steps=2)
    assert trainer.strategy._timeout == datetime.timedelta(minutes=30) + datetime.timedelta(seconds=3 * 600)
    cfg.trainer.strategy.timeout_s = 120
    assert stages.build_trainer(cfg, tmp_path / "stage", max_steps=2).strategy._timeout.total_seconds() == 120
    cfg.trainer.strategy.timeout_s = "soon"
    with pytest.raises(ConfigError, match="timeout_s must be a positive number"):
        stages.build_trainer(cfg, tmp_path / "stage", max_steps=2)


def test_under_ddp_rank_zero_evaluates_and_every_rank_meets_at_the_barrier(tmp_path):
    from types import SimpleNamespace

    from vidar.callbacks import AlohaEvalCallback

    evaluated, barriers = [], []
    callback = AlohaEvalCallback(lambda module: None, episodes=2, episode_budget_s=900)
    assert callback.wait_budget_s == 1800
    callback._evaluate = lambda trainer, module, epoch: evaluated.append(trainer.global_rank)
    for rank in (1, 0):
        trainer = SimpleNamespace(sanity_checking=False, default_root_dir=str(tmp_path / "finetune"), global_step=5,
                                  global_rank=rank, is_global_zero=rank == 0, world_size=2,
                                  strategy=SimpleNamespace(barrier=lambda name, rank=rank: barriers.append((rank, name))))
        callback.run(trainer, None)
    assert evaluated == [0] and [r for r, _ in barriers] == [1, 0] and callback._evaluated_step == 5
