"""G conditioned on the joint state (`video.state_conditioning`): what only the state tells is learned, sampling
needs the state exactly when the model was trained with it, and a run trains, generates and acts with it."""

from __future__ import annotations

import json
import shutil

import lightning as L  # noqa: F401  (first: triton before MuJoCo's GL, see vidar/sim/__init__.py)
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from conftest import TINY
from vidar.backbones.tiny_dit import TinyDiT
from vidar.errors import ConfigError
from vidar.video.module import VideoDiffusionModule
from vidar.video.pipeline import VideoPipeline
from vidar.video.state import StateEncoder, state_statistics, text_token_dim


def tiny_backbone(depth: int = 2) -> TinyDiT:
    torch.manual_seed(0)
    return TinyDiT(dim=64, depth=depth, heads=4, text_dim=32, text_layers=1, patch_size=(1, 4, 4))


def test_the_state_token_carries_what_the_frame_and_prompt_cannot():
    """Two clips share their first frame and prompt and differ in their future; only the state tells which. A
    state-conditioned model learns both futures, and sampling with a state lands on that state's future."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    first = torch.rand(1, 3, 48, 32, generator=gen) * 2 - 1
    futures = [torch.full((3, 3, 48, 32), value) for value in (-0.6, 0.6)]
    videos = torch.stack([torch.cat([first, future]) for future in futures])  # [2, 4, 3, 48, 32]
    states = torch.stack([torch.linspace(-1, 1, 14), torch.linspace(1, -1, 14)])
    backbone = tiny_backbone(depth=1)
    module = VideoDiffusionModule(backbone, text_dropout=0.0, timestep_sampler="uniform",
                                  state_encoder=StateEncoder(14, text_token_dim(backbone), *state_statistics(states)))
    batch, batch_states, prompts = videos.repeat(2, 1, 1, 1, 1), states.repeat(2, 1), ["move"] * 4
    probe_t, probe_noise = torch.linspace(0.1, 0.9, 4), torch.randn(4, 3, 4, 48, 32)

    def probe(with_states: torch.Tensor) -> float:
        with torch.no_grad():
            return module.flow_loss(batch, prompts, t=probe_t, noise=probe_noise, states=with_states).item()

    optimizer = torch.optim.AdamW([*backbone.parameters(), *module.state_encoder.parameters()], lr=1e-3)
    for _ in range(200):
        loss = module.flow_loss(batch, prompts, states=batch_states)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    right, swapped = probe(batch_states), probe(batch_states.flip(0))
    assert right < swapped / 3, (right, swapped)

    module.eval()
    samples = module.generate(first.repeat(2, 1, 1, 1), ["move", "move"], num_frames=4, seeds=[0], steps=10,
                              guidance_scale=1.0, states=states)[:, 0, 1:]
    for i, j in ((0, 1), (1, 0)):
        own, other = ((samples[i] - futures[i]) ** 2).mean(), ((samples[i] - futures[j]) ** 2).mean()
        assert own < other / 4, (i, own.item(), other.item())


def test_sampling_needs_states_exactly_when_the_model_conditions_on_them():
    backbone = tiny_backbone().eval()
    first = torch.zeros(2, 3, 48, 32)
    plain = VideoPipeline(backbone, steps=2, guidance_scale=2.0)
    assert not plain.uses_state
    with pytest.raises(ConfigError, match="trained without state conditioning"):
        plain(first, ["a", "b"], num_frames=4, states=torch.zeros(2, 14))
    encoder = StateEncoder(14, text_token_dim(backbone)).eval()
    for p in backbone.final.parameters():  # leave zero init so the condition shows in the sample
        torch.nn.init.normal_(p, std=0.05)
    conditioned = VideoPipeline(backbone, steps=2, guidance_scale=2.0, encode_state=encoder)
    with pytest.raises(ConfigError, match="pass the joint state"):
        conditioned(first, ["a", "b"], num_frames=4)
    with pytest.raises(ConfigError, match=r"\[2, 14\]"):
        conditioned(first, ["a", "b"], num_frames=4, states=torch.zeros(2, 7))
    states = torch.stack([torch.zeros(14), torch.ones(14)])
    a = conditioned(first, ["a", "a"], num_frames=4, seeds=[3, 4], states=states)
    again = conditioned(first, ["a", "a"], num_frames=4, seeds=[3, 4], states=states)
    torch.testing.assert_close(a, again)
    assert not torch.allclose(a[0], a[1])  # same frame, prompt and seeds: the state alone differs
    one_by_one = conditioned(first[1:], ["a"], num_frames=4, seeds=[3, 4], states=states[1:], )
    torch.testing.assert_close(a[1:], one_by_one)  # a row does not depend on the others in the batch


def test_state_statistics_standardise_and_a_constant_joint_is_not_divided_by_zero():
    states = torch.tensor([[0.0, 2.0, 5.0], [2.0, 4.0, 5.0]])
    mean, std = state_statistics(states)
    torch.testing.assert_close(mean, torch.tensor([1.0, 3.0, 5.0]))
    encoder = StateEncoder(3, 8, mean, std)
    assert encoder.std[2] > 0 and encoder(states).shape == (2, 1, 8)
    with pytest.raises(ConfigError, match="3-dim joint states"):
        encoder(torch.zeros(2, 4))
    with pytest.raises(ConfigError, match="training clips' joint states"):
        state_statistics(torch.zeros(0, 3))


def test_a_state_conditioned_run_trains_generates_and_acts(run_cli, tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    shutil.rmtree(run / "video")  # the IDM stays; the video model trains again, on the state too
    trained = run_cli("train", *TINY, "stage=[finetune]", "target=video", "video.state_conditioning=true",
                      f"hydra.run.dir={run}")
    assert trained.returncode == 0, trained.stderr[-3000:]
    weights = load_file(str(run / "video" / "finetune" / "weights.safetensors"))
    assert {"state_encoder.mean", "state_encoder.std", "state_encoder.net.0.weight"} <= set(weights)
    assert weights["state_encoder.std"].shape == (14,) and float(weights["state_encoder.std"].max()) > 1e-3

    generated = run_cli("generate", f"run={run}", "samples=2", "steps=2", f"hydra.run.dir={tmp_path / 'gen'}")
    assert generated.returncode == 0, generated.stderr[-3000:]
    assert len(json.loads((tmp_path / "gen" / "generate.json").read_text())["videos"]) == 2

    out = tmp_path / "eval"
    acted = run_cli("eval", "policy=vidar", f"policy.run={run}", "reranker=none", "policy.steps=2", "episodes=1",
                    "max_steps=30", "camera_height=24", "camera_width=32", "video_episodes=0", "progress=false",
                    f"hydra.run.dir={out}")
    assert acted.returncode == 0, acted.stderr[-3000:]
    chunks = json.loads((out / "results.json").read_text())["per_episode"][0]["policy"]["chunks"]
    assert chunks and np.isfinite(chunks[0]["generation_s"])


def test_a_batch_without_joint_states_is_an_error_that_names_the_fix():
    backbone = tiny_backbone(depth=1)
    module = VideoDiffusionModule(backbone, state_encoder=StateEncoder(14, text_token_dim(backbone)))
    batch = {"video": torch.zeros(2, 4, 3, 48, 32), "prompt": ["a", "b"]}
    with pytest.raises(ConfigError, match=r"carry none .*stage=\[finetune\].*state_conditioning=false"):
        module.training_step(batch, 0)
    assert VideoDiffusionModule(backbone).first_states(batch) is None  # without the token, no states needed


def test_resuming_with_the_state_token_switched_is_an_error_that_names_it(compose_config, tmp_path):
    from vidar.checkpoints import key_difference
    from vidar.commands.train import train

    stage = ("target=video", "stage=[finetune]", "callbacks.checkpoint.every_n_train_steps=1")
    train(compose_config(*stage, "video.state_conditioning=true"), tmp_path)
    (tmp_path / "video/finetune/weights.safetensors").unlink()  # as if the stage had been interrupted
    last = tmp_path / "video/finetune/checkpoints/last.ckpt"
    before = last.read_bytes()
    with pytest.raises(ConfigError, match=r"only in the checkpoint: state_encoder\.\* \(\d+ tensors\).*"
                                          r"the same video.state_conditioning"):
        train(compose_config(*stage), tmp_path)
    assert last.read_bytes() == before  # nothing was overwritten
    assert key_difference({"a.w", "b.w"}, {"a.w", "c.w", "c.b"}) == (
        "only in the checkpoint: b.* (1 tensor); only in the model: c.* (2 tensors)")
    assert key_difference({"a.w"}, {"a.w"}) == ""
