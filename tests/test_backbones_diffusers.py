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

    with pytest.raises(ConfigError, match=r"cannot load .*tokenizer: OSError: no vocabulary file; see the layout for"):
        load_local_parts(tmp_path, {**loaders, "tokenizer": broken}, "backbone=x", layout)
    with pytest.raises(ConfigError, match=r"backbone=x needs weights: see the layout for PATH"):
        load_local_parts(None, loaders, "backbone=x", layout)


@pytest.mark.parametrize("name", ADAPTERS)
def test_bf16_keeps_float32_master_weights_and_timesteps_so_a_small_step_changes_the_weights(name):
    cls, frozen, (frames, height, width) = ADAPTERS[name]
    torch.manual_seed(0)
    backbone = cls(preset="tiny", dtype="bfloat16")
    assert all(p.dtype == torch.float32 for p in backbone.transformer.parameters())
    encoders = [getattr(backbone, part) for part in frozen if part.startswith("text_encoder")]
    assert all(p.dtype == torch.bfloat16 for encoder in encoders for p in encoder.parameters())
    seen = []
    hook = backbone.transformer.register_forward_pre_hook(lambda m, args: seen.append(args[1].dtype))
    # twice as wide: torch 2.14's bf16 CPU convolutions go wrong on 1-pixel-wide outputs (bench/check_bf16_conv.py)
    video = torch.rand(1, frames, 3, height, 2 * width) * 2 - 1
    with torch.no_grad():
        x1 = backbone.encode(video)
        text = backbone.encode_text(["pick up the cube"])
    t = torch.full((1, x1.shape[2]), 0.3)
    t[:, 0] = 1.0
    before = [p.detach().clone() for p in backbone.transformer.parameters()]
    optimizer = torch.optim.AdamW(backbone.trainable_parameters(), lr=2e-5, weight_decay=0.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # what trainer.precision=bf16-mixed does
        loss = (backbone.velocity(torch.randn_like(x1), t, text).float() - x1).pow(2).mean()
    loss.backward()
    optimizer.step()
    hook.remove()
    assert seen == [torch.float32]  # timesteps reach the transformer in float32
    moved = [(a != p.detach()).float().mean().item() for a, p in zip(before, backbone.transformer.parameters())
             if p.grad is not None and p.grad.abs().sum() > 0]
    assert moved and sum(moved) / len(moved) > 0.9  # a 2e-5 step moves float32 weights; in bf16 it rounds away


def test_a_hub_id_is_fetched_into_the_cache_with_only_the_parts_vidar_loads(tmp_path, monkeypatch):
    import huggingface_hub

    from vidar.backbones.diffusers_common import check_local_parts

    snapshot = tmp_path / "hub" / "snapshot"
    for name in ("transformer", "vae"):
        (snapshot / name).mkdir(parents=True)
    asked = []

    def download(repo_id, allow_patterns=None, **kwargs):
        asked.append((repo_id, sorted(allow_patterns)))
        return str(snapshot)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", download)
    layout = lambda folder: f"see the layout for {folder}"  # noqa: E731
    monkeypatch.chdir(tmp_path)  # no local folder of that name
    assert check_local_parts("Org/Model-1.0", ["transformer", "vae"], "backbone=x", layout) == snapshot
    assert asked == [("Org/Model-1.0", ["model_index.json", "transformer/*", "vae/*"])]
    with pytest.raises(ConfigError, match="weights folder .*snapshot lacks tokenizer/"):
        check_local_parts("Org/Model-1.0", ["transformer", "tokenizer"], "backbone=x", layout)
    (tmp_path / "Org" / "Model-1.0" / "transformer").mkdir(parents=True)  # a local folder of that path wins
    with pytest.raises(ConfigError, match="Org/Model-1.0 lacks vae/"):
        check_local_parts("Org/Model-1.0", ["transformer", "vae"], "backbone=x", layout)
    assert len(asked) == 2


def test_a_hub_id_offline_says_how_to_get_a_local_folder(tmp_path, monkeypatch):
    from huggingface_hub import constants

    from vidar.backbones.diffusers_common import check_local_parts

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)  # read when called: no network is tried
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"neither a local folder nor a model the hub gives .*hf download "
                                          r"Wan-AI/Wan2.2-TI2V-5B-Diffusers --local-dir DIR"):
        check_local_parts("Wan-AI/Wan2.2-TI2V-5B-Diffusers", ["transformer"], "backbone=wan22", str)


@pytest.mark.parametrize("name", ADAPTERS)
def test_a_local_weights_folder_trains_generates_exports_and_reloads_through_the_real_preset(name, run_cli, tmp_path):
    from conftest import TINY_DATA
    from safetensors.torch import load_file

    cls, _, (frames, height, width) = ADAPTERS[name]
    preset, tokens = {"wan22": ("ti2v_5b", 64), "hunyuan": ("i2v_13b", 128)}[name]
    torch.manual_seed(0)
    tiny = cls(preset="tiny")
    tiny.export_pretrained(tmp_path / "weights")  # every part's save_pretrained: the real preset's folder layout
    backbone = [f"backbone={name}", f"backbone.preset={preset}", f"backbone.pretrained={tmp_path / 'weights'}",
                f"backbone.params.max_text_tokens={tokens}"]
    data = [o for o in TINY_DATA if not o.startswith(("data.num_frames", "data.height", "data.width"))]
    run = tmp_path / "run"
    trained = run_cli("train", *backbone, "target=video", "stage=[finetune]", *data, f"data.num_frames={frames}",
                      f"data.height={height}", f"data.width={width}", "trainer.max_steps=2", f"hydra.run.dir={run}")
    assert trained.returncode == 0, trained.stderr[-3000:]
    generated = run_cli("generate", f"run={run}", "samples=1", "steps=1", f"hydra.run.dir={tmp_path / 'generate'}")
    assert generated.returncode == 0 and (tmp_path / "generate/generate.json").is_file(), generated.stderr[-3000:]
    exported = run_cli("export", f"run={run}", f"out={tmp_path / 'export'}", f"hydra.run.dir={tmp_path / 'x'}")
    assert exported.returncode == 0, exported.stderr[-3000:]
    assert (tmp_path / "export/vae").is_symlink()  # frozen parts link to the folder they came from

    reloaded = cls(preset=preset, pretrained=str(tmp_path / "export"), max_text_tokens=tokens)
    weights = load_file(run / "video/finetune/weights.safetensors")
    state = reloaded.transformer.state_dict()
    assert all(torch.equal(state[k], weights[f"backbone.transformer.{k}"]) for k in state)
    assert any(not torch.equal(v, tiny.transformer.state_dict()[k]) for k, v in state.items())  # it trained

    shard = next((tmp_path / "export/transformer").glob("*.safetensors"))
    shard.write_bytes(b"not a safetensors file")
    with pytest.raises(ConfigError, match=r"cannot load .*transformer"):
        cls(preset=preset, pretrained=str(tmp_path / "export"), max_text_tokens=tokens)
