"""What the diffusers adapters share (`DiffusersBackbone`), for each of them: frozen parts, checkpointing, the CLI."""

from __future__ import annotations

import pytest
import torch

from vidar.backbones.diffusers_common import load_local_parts
from vidar.backbones.hunyuan import HunyuanBackbone
from vidar.backbones.wan22 import Wan22Backbone
from vidar.errors import ConfigError

#: each adapter, its frozen parts, and a clip on its grid (4k+1 frames, sides divisible by 32 / 16)
ADAPTERS = {
    "wan22": (Wan22Backbone, ("vae", "text_encoder"), (5, 96, 32)),
    "hunyuan": (HunyuanBackbone, ("vae", "text_encoder", "text_encoder_2"), (5, 48, 32)),
}


@pytest.mark.parametrize("name", ADAPTERS)
def test_frozen_parts_stay_out_of_training_and_checkpointing_reaches_the_transformer(name):
    cls, frozen, _ = ADAPTERS[name]
    torch.manual_seed(0)
    backbone = cls(preset="tiny", gradient_checkpointing=True)
    assert {id(p) for p in backbone.trainable_parameters()} == {id(p) for p in backbone.transformer.parameters()}
    parts = [getattr(backbone, part) for part in frozen]
    assert not any(p.requires_grad for part in parts for p in part.parameters())
    backbone.train()
    assert backbone.transformer.training and not any(part.training for part in parts)
    assert backbone.transformer.gradient_checkpointing


@pytest.mark.parametrize("name", ADAPTERS)
def test_cli_trains_the_tiny_preset_on_cpu(name, run_cli, tmp_path):
    from conftest import TINY_DATA

    frames, height, width = ADAPTERS[name][2]
    overrides = [o for o in TINY_DATA if not o.startswith(("data.num_frames", "data.height", "data.width"))]
    result = run_cli("train", f"backbone={name}", "backbone.preset=tiny", "target=video", "stage=[finetune]",
                     *overrides, f"data.num_frames={frames}", f"data.height={height}", f"data.width={width}",
                     "trainer.max_steps=2", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "video/finetune/weights.safetensors").is_file()


def test_local_parts_load_in_order_and_a_failing_part_is_named(tmp_path):
    for name in ("model", "tokenizer"):
        (tmp_path / name).mkdir()
    layout = lambda folder: f"see the layout for {folder}"  # noqa: E731
    loaders = {"model": lambda path: path.name, "tokenizer": lambda path: path.name.upper()}
    assert load_local_parts(tmp_path, loaders, "backbone=x", layout) == ("model", "TOKENIZER")

    def broken(path):
        raise OSError("no vocabulary file")

    with pytest.raises(ConfigError, match=r"cannot load .*tokenizer: no vocabulary file; see the layout for"):
        load_local_parts(tmp_path, {**loaders, "tokenizer": broken}, "backbone=x", layout)
    with pytest.raises(ConfigError, match=r"backbone=x needs weights: see the layout for PATH"):
        load_local_parts(None, loaders, "backbone=x", layout)
