"""`backbone=wan22`: the Wan2.2 TI2V adapter over diffusers, built tiny and offline."""

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler, WanTransformer3DModel

from vidar.backbones.diffusers_common import load_diffusers_model
from vidar.backbones.wan22 import Wan22Backbone
from vidar.errors import ConfigError
from vidar.backbones import diffusers_time
from vidar.video import flow
from vidar.video.module import VideoDiffusionModule

FRAMES, HEIGHT, WIDTH = 5, 96, 32  # 4k+1 frames; 32 = VAE stride 16 x Wan patch 2; ALOHA layout: height 3n


@pytest.fixture(scope="module")
def tiny() -> Wan22Backbone:
    torch.manual_seed(0)
    return Wan22Backbone(preset="tiny")


def test_tiny_preset_builds_offline_with_the_ti2v_5b_layout(tiny):
    video = torch.rand(2, FRAMES, 3, HEIGHT, WIDTH) * 2 - 1
    latents = tiny.encode(video)
    assert latents.shape == (2, 48, tiny.latent_frames(FRAMES), HEIGHT // 16, WIDTH // 16) == (2, 48, 2, 6, 2)
    assert tiny.decode(latents).shape == video.shape
    text = tiny.encode_text(["pick up the cube", ""])
    assert text.tokens.shape == (2, 64, 16) and text.mask[0].sum() > text.mask[1].sum() >= 1
    assert (text.tokens[~text.mask] == 0).all()  # zero past the prompt, as diffusers' pipelines pad
    times = torch.tensor([[1.0, 0.3], [1.0, 0.8]])
    assert tiny.velocity(latents, times, text).shape == latents.shape


def test_clips_off_the_vae_grid_are_padded_and_generation_crops_back(tiny, caplog, monkeypatch):
    from vidar.backbones import diffusers_common
    from vidar.backbones.diffusers_common import pad_to_grid

    monkeypatch.setattr(diffusers_common, "_WARNED", set())  # each padding warns once per process

    assert tiny.latent_frames(8) == tiny.latent_frames(9) == 3
    clip = torch.rand(1, 8, 3, 72, 64) * 2 - 1  # the embedded default's clips
    padded = pad_to_grid(clip, 4, (32, 32), "test")
    assert padded.shape == (1, 9, 3, 96, 64)
    torch.testing.assert_close(padded[:, :8, :, :72], clip)  # the clip itself is untouched
    torch.testing.assert_close(padded[:, 8], padded[:, 7])  # the last frame repeats
    torch.testing.assert_close(padded[:, :8, :, 72:], clip[:, :, :, -1:].expand(-1, -1, -1, 24, -1))  # edges too
    with caplog.at_level("WARNING"):
        latents = tiny.encode(clip)
    assert latents.shape == (1, 48, 3, 6, 4)
    assert "8 frames to 9" in caplog.text and "data.num_frames=9" in caplog.text and "data.height=96" in caplog.text
    module = VideoDiffusionModule(tiny, sample_steps=1, guidance_scale=1.0)
    video = module.generate(clip[:, 0], ["pick up the cube"], num_frames=8, seeds=[0, 1])
    assert video.shape == (1, 2, 8, 3, 72, 64)


def test_first_frame_tokens_get_timestep_zero_and_others_the_converted_time(tiny):
    timesteps = tiny.diffusers_timesteps(torch.tensor([[1.0, 0.25]]), torch.Size((1, 48, 2, 4, 2)))
    tokens_per_frame = (4 // 2) * (2 // 2)
    assert timesteps.shape == (1, 2 * tokens_per_frame)
    torch.testing.assert_close(timesteps[0, :tokens_per_frame], torch.zeros(tokens_per_frame))
    torch.testing.assert_close(timesteps[0, tokens_per_frame:], torch.full((tokens_per_frame,), 750.0))


def test_one_adapter_step_equals_a_diffusers_scheduler_step_on_the_raw_model_output(tiny):
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    scheduler.set_timesteps(6)
    i = 2
    sigma, sigma_next = scheduler.sigmas[i], scheduler.sigmas[i + 1]
    t, t_next = diffusers_time.from_diffusers_sigma(sigma), diffusers_time.from_diffusers_sigma(sigma_next)
    x = torch.randn(1, 48, 2, 4, 2, generator=torch.Generator().manual_seed(1))
    text = tiny.encode_text(["pick up the cube"])
    times = torch.full((1, 2), float(t))
    with torch.no_grad():
        ours = flow.euler_step(x, tiny.velocity(x, times, text), t, t_next)
        raw = tiny.transformer(x, scheduler.timesteps[i].expand(1), text.tokens, return_dict=False)[0]
    theirs = scheduler.step(raw, scheduler.timesteps[i], x).prev_sample
    torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)


def test_generation_keeps_the_first_latent_frame_equal_to_the_observation(tiny):
    module = VideoDiffusionModule(tiny, sample_steps=2, guidance_scale=2.0)
    first = torch.rand(1, 3, HEIGHT, WIDTH) * 2 - 1
    captured = {}
    decode = tiny.decode

    def spy(latents):  # the pipeline decodes one candidate at a time
        captured.setdefault("latents", []).append(latents)
        return decode(latents)

    tiny.decode = spy
    try:
        video = module.generate(first, ["pick up the cube"], num_frames=FRAMES, seeds=[0, 1])
    finally:
        del tiny.decode
    assert video.shape == (1, 2, FRAMES, 3, HEIGHT, WIDTH)
    observation = tiny.encode(first[:, None])[:, :, :1]
    for k in range(2):
        torch.testing.assert_close(captured["latents"][k][0, :, :1], observation[0])


def test_ti2v_5b_without_weights_says_what_folder_is_expected(tmp_path):
    with pytest.raises(ConfigError, match=r"transformer/.*vae/.*text_encoder/.*tokenizer/.*preset=tiny"):
        Wan22Backbone(preset="ti2v_5b")
    with pytest.raises(ConfigError, match=r"does not exist.*preset=tiny"):
        Wan22Backbone(preset="ti2v_5b", pretrained=str(tmp_path / "nothing"))
    (tmp_path / "transformer").mkdir()
    with pytest.raises(ConfigError, match=r"lacks vae/, text_encoder/, tokenizer/"):
        Wan22Backbone(preset="ti2v_5b", pretrained=str(tmp_path))
    with pytest.raises(ConfigError, match="preset must be one of"):
        Wan22Backbone(preset="huge")


def test_export_round_trips_and_a_local_folder_loads_offline_as_ti2v_5b(tiny, tmp_path):
    tiny.export_transformer(tmp_path / "transformer")
    assert (tmp_path / "transformer/diffusion_pytorch_model.safetensors").is_file()
    loaded = load_diffusers_model(WanTransformer3DModel, tmp_path / "transformer", torch.float32)
    for key, value in tiny.transformer.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    tiny.vae.save_pretrained(tmp_path / "vae")
    tiny.text_encoder.save_pretrained(tmp_path / "text_encoder")
    tiny.tokenizer.save_pretrained(tmp_path / "tokenizer")
    backbone = Wan22Backbone(preset="ti2v_5b", pretrained=str(tmp_path), max_text_tokens=64)
    x, times = torch.randn(1, 48, 2, 4, 2), torch.tensor([[1.0, 0.4]])
    with torch.no_grad():
        torch.testing.assert_close(backbone.velocity(x, times, backbone.encode_text(["open the box"])),
                                   tiny.velocity(x, times, tiny.encode_text(["open the box"])))
