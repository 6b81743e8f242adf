"""Trainer presets past one device (trainer=ddp|fsdp|deepspeed) and the SLURM launcher preset."""

import hashlib
import importlib.util
import json
import os
from pathlib import Path

import lightning as L
import pytest
from hydra import compose, initialize_config_dir

from vidar import builders
from vidar.paths import config_dir
from vidar.training.distributed import build_strategy

TESTS = Path(__file__).resolve().parent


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
        f"hydra.run.dir={tmp_path / 'run'}", timeout=180,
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
    strategy = build_strategy(builders.plain(cfg.trainer.strategy), builders.build_idm(cfg.idm))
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

    result = run_cli("train", "-m", *TINY, "hydra/launcher=submitit_local", "target=video", "stage=[finetune]",
                     "video.timestep_shift=1.0,3.0", f"hydra.sweep.dir={tmp_path}", timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    for job, shift in (("0", "1.0"), ("1", "3.0")):
        assert json.loads((tmp_path / job / "video/finetune/stage.json").read_text())["global_step"] == 2
        assert f"timestep_shift: {shift}" in (tmp_path / job / "config.yaml").read_text()
    assert list((tmp_path / ".submitit").iterdir())  # the jobs went through submitit
