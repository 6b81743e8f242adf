"""train's config typed at the command: every key vidar owns checked once, before anything is collected."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf, open_dict

from vidar.commands.train import train
from vidar.errors import ConfigError
from vidar.training.settings import TrainSettings


def test_the_shipped_config_becomes_typed_settings_with_the_yaml_values(compose_config):
    cfg = compose_config("stage.finetune.lr=1e-4", "video.sampler=unipc", "data.fps=7.5")
    run = TrainSettings.from_config(cfg)
    assert [s.name for s in run.stages] == list(cfg.stage)
    finetune = run.stages[-1]
    assert finetune.optim(run.backbone_optim).lr == 1e-4  # the stage's own lr, the backbone's warm-up
    assert finetune.optim(run.backbone_optim).warmup_steps == cfg.backbone.optim.warmup_steps
    assert run.video.sampler == "unipc" and run.clips.fps == 7.5 and isinstance(run.clips.batch_size, int)
    assert run.idm_train.max_steps == cfg.idm.train.max_steps and run.idm_optim.lr == cfg.idm.optim.lr
    assert run.runner.trainer._target_ == "lightning.Trainer"


@pytest.mark.parametrize("override, message", [
    ("+video.sample_step=4", r"video has no key\(s\) sample_step; its keys are: timestep_sampler"),
    ("video.sample_steps=many", "video.sample_steps must be an int, got 'many'"),
    ("video.sampler=rk4", "video.sampler must be one of euler, unipc, got 'rk4'"),
    ("video.encoding_cache=sometimes", "video.encoding_cache must be one of auto, True, False"),
    ("stage.finetune.data=elsewhere", "stage.finetune.data must be one of target, mixture"),
    ("+stage.finetune.max_step=5", r"stage.finetune has no key\(s\) max_step"),
    ("idm.train.batch_size=null", "idm.train.batch_size must be set"),
    ("data.height=tall", "data.height must be an int"),
    ("target=everything", "target='everything' is not one of video, idm, progress, bc, all"),
    ("seed=-1", "seed must be a non-negative int"),
    ("callbacks.checkpoint.every_n_train_steps=???", r"callbacks.checkpoint.every_n_train_steps must be set \(it is"),
])
def test_a_wrong_key_or_value_names_the_key(compose_config, override, message):
    with pytest.raises(ConfigError, match=message):
        TrainSettings.from_config(compose_config(override))


def test_a_plugin_yaml_without_an_optimizer_is_told_what_to_add(compose_config):
    cfg = compose_config()
    with open_dict(cfg):
        del cfg.backbone.optim["warmup_steps"]
    with pytest.raises(ConfigError, match=r"backbone.optim lacks warmup_steps; set it in its YAML"):
        TrainSettings.from_config(cfg)


def test_train_stops_on_a_bad_key_before_collecting_anything(compose_config, tmp_path):
    cfg = compose_config(f"data.root={tmp_path / 'never'}", "video.sample_steps=many")
    with pytest.raises(ConfigError, match="video.sample_steps"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "never").exists() and not (tmp_path / "run").exists()
    assert OmegaConf.select(cfg, "video.sample_steps") == "many"  # the config is read, never changed


def test_options_on_a_callback_the_preset_lacks_are_an_error_before_collecting(compose_config, tmp_path):
    # experiment=cpu_policy sets callbacks.aloha_eval options; callbacks=default has no aloha_eval to receive them
    experiment = ("experiment=cpu_policy", "callbacks=default")
    cfg = compose_config(*experiment, f"data.root={tmp_path / 'never'}", tiny=False)
    with pytest.raises(ConfigError, match=r"callbacks.aloha_eval has no _target_.*callbacks.aloha_eval=null"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "never").exists() and not (tmp_path / "run").exists()
    TrainSettings.from_config(compose_config(*experiment, "callbacks.aloha_eval=null", tiny=False))
