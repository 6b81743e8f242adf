"""Loading a trained run back (vidar.runs): config, video stage weights or its latest checkpoint, the IDM."""

from __future__ import annotations

import importlib.util
import json
import shutil

import pytest
import torch
from omegaconf import OmegaConf

from vidar.commands import train as train_command
from vidar.errors import ConfigError
from vidar.runs import identity, load_idm, load_video, read_config
from vidar.checkpoints import LAST, WEIGHTS, same_model


def test_weights_identity_ignores_where_weights_come_from_but_not_their_shapes():
    base = {"name": "wan22", "params": json.dumps({"preset": "tiny", "pretrained": None, "gradient_checkpointing": False})}
    moved = {"name": "wan22", "params": json.dumps({"preset": "tiny", "pretrained": "/new/place",
                                                    "gradient_checkpointing": True})}
    other = {"name": "wan22", "params": json.dumps({"preset": "ti2v_5b", "pretrained": None})}
    assert same_model(base, moved) and not same_model(base, other) and not same_model(None, base)


def test_a_run_loads_from_its_weights_and_while_it_trains_from_its_latest_checkpoint(tiny_run, tmp_path):
    module, cfg = load_video(tiny_run, device="cpu")
    assert not module.training and cfg.data.height == 48
    idm, _ = load_idm(tiny_run, device="cpu")
    assert next(idm.parameters()).device.type == "cpu"
    in_progress = tmp_path / "run"
    shutil.copytree(tiny_run, in_progress)
    (in_progress / "video" / "finetune" / WEIGHTS).unlink()  # as if the stage were still training
    assert (in_progress / "video" / "finetune" / LAST).is_file()
    from_checkpoint, _ = load_video(in_progress, device="cpu")
    for (name, a), (_, b) in zip(module.state_dict().items(), from_checkpoint.state_dict().items()):
        torch.testing.assert_close(a, b, msg=name)
    shutil.rmtree(in_progress / "video")
    with pytest.raises(ConfigError, match="holds neither weights.safetensors nor checkpoints/last.ckpt"):
        load_video(in_progress, device="cpu")


def test_a_run_saved_before_newer_train_keys_existed_still_loads(tiny_run, tmp_path):
    old = tmp_path / "old_run"
    shutil.copytree(tiny_run, old)
    cfg = OmegaConf.load(old / "config.yaml")
    for key in ("bc", "reranker"):  # keys later versions of train added
        cfg.pop(key, None)
    OmegaConf.save(cfg, old / "config.yaml")
    module, _ = load_video(old, device="cpu")
    assert not module.training


def test_a_run_training_under_deepspeed_loads_from_its_checkpoint_folder(tiny_run, tmp_path):
    """DeepSpeed's layout as Lightning writes it: last.ckpt/<tag>/mp_rank_00_model_states.pt with the module's
    weights and Lightning's own entries (global step, vidar's identity) beside them."""
    module, _ = load_video(tiny_run, device="cpu")
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    stage = run / "video" / "finetune"
    lightning = torch.load(stage / LAST, map_location="cpu", weights_only=True)
    (stage / WEIGHTS).unlink()
    (stage / LAST).unlink()
    states = stage / LAST / "checkpoint" / "mp_rank_00_model_states.pt"
    states.parent.mkdir(parents=True)
    extra = {k: v for k, v in lightning.items() if k not in ("state_dict", "optimizer_states")}
    torch.save({"module": {f"_forward_module.{k}": v for k, v in lightning["state_dict"].items()}, **extra}, states)
    loaded, _ = load_video(run, device="cpu")
    for (name, a), (_, b) in zip(module.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(a, b, msg=name)
    if importlib.util.find_spec("deepspeed") is not None:
        return
    # ZeRO-3 keeps placeholders there; its shards need DeepSpeed itself
    torch.save({"module": {k: torch.empty(0) for k in lightning["state_dict"]}, **extra}, states)
    with pytest.raises(ConfigError, match="ZeRO-3 checkpoint.*vidar\\[deepspeed\\]"):
        load_video(run, device="cpu")


def test_the_config_is_written_when_training_starts(compose_config, tmp_path, monkeypatch):
    seen = []

    def stop(cfg, run_dir, *rest):  # train_idm also gets the resolved embodiment
        seen.append((run_dir / "config.yaml").is_file())
        raise KeyboardInterrupt("stopped on purpose")

    monkeypatch.setattr(train_command, "train_idm", stop)
    with pytest.raises(KeyboardInterrupt):
        train_command.train(compose_config("target=idm"), tmp_path)
    assert seen == [True]


def test_a_moved_weights_folder_is_given_at_load_time(compose_config, tmp_path):
    cfg = compose_config("backbone=wan22", "backbone.preset=tiny", tiny=False)
    OmegaConf.save(cfg, tmp_path / "config.yaml")
    moved = read_config(tmp_path, pretrained="/data/Wan2.2-TI2V-5B-Diffusers")
    assert moved.backbone.params.pretrained == "/data/Wan2.2-TI2V-5B-Diffusers"
    assert same_model(identity(cfg.backbone), identity(moved.backbone))
    OmegaConf.save(compose_config(), tmp_path / "config.yaml")
    with pytest.raises(ConfigError, match="takes no `pretrained` folder"):
        read_config(tmp_path, pretrained="/somewhere")
