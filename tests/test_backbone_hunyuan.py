"""`backbone=hunyuan`: the HunyuanVideo-I2V (token_replace) adapter over diffusers, built tiny and offline."""

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler, HunyuanVideoTransformer3DModel

from vidar.backbones.base import TextCondition
from vidar.backbones.diffusers_common import load_diffusers_model
from vidar.backbones.hunyuan import PROMPT_TEMPLATE, HunyuanBackbone
from vidar.errors import ConfigError
from vidar.backbones import diffusers_time
from vidar.video import flow
from vidar.video.module import VideoDiffusionModule

FRAMES, HEIGHT, WIDTH = 5, 48, 32  # 4k+1 frames; 16 = VAE stride 8 x patch 2; ALOHA layout: height 3n
TEXT_DIM = 16  # the tiny transformer's text_embed_dim


@pytest.fixture(scope="module")
def tiny() -> HunyuanBackbone:
    torch.manual_seed(0)
    return HunyuanBackbone(preset="tiny")


def test_tiny_preset_builds_offline_with_the_i2v_layout(tiny):
    assert tiny.transformer.config.image_condition_type == "token_replace"
    assert tiny.scaling_factor == pytest.approx(0.476986)
    video = torch.rand(2, FRAMES, 3, HEIGHT, WIDTH) * 2 - 1
    latents = tiny.encode(video)
    assert latents.shape == (2, 16, tiny.latent_frames(FRAMES), HEIGHT // 8, WIDTH // 8) == (2, 16, 2, 6, 4)
    assert tiny.decode(latents).shape == video.shape
    times = torch.tensor([[1.0, 0.3], [1.0, 0.8]])
    assert tiny.velocity(latents, times, tiny.encode_text(["pick up the cube", ""])).shape == latents.shape


def test_text_is_the_prompt_cropped_out_of_the_template_plus_the_pooled_clip_vector(tiny):
    text = tiny.encode_text(["pick up the cube", ""])
    assert text.tokens.shape == (2, 128, TEXT_DIM) and text.pooled.shape == (2, 8)
    prompt_tokens = tiny.tokenizer("pick up the cube", add_special_tokens=False).input_ids
    full = tiny.tokenizer(PROMPT_TEMPLATE.format("pick up the cube")).input_ids
    assert full[tiny.crop_start:tiny.crop_start + len(prompt_tokens)] == prompt_tokens  # the crop starts at the prompt
    assert text.mask.sum(1).tolist() == [len(prompt_tokens) + 1, 1]  # prompt + <|eot_id|>; the empty prompt: eot
    assert (text.tokens[~text.mask] == 0).all()
    assert not torch.allclose(text.pooled[0], text.pooled[1])
    both = TextCondition.cat(text, text.repeat_interleave(2))  # the pooled vector follows its prompt
    torch.testing.assert_close(both.pooled, text.pooled[[0, 1, 0, 0, 1, 1]])


def test_clips_off_the_vae_grid_are_padded_with_a_warning(tiny, caplog, monkeypatch):
    from vidar.backbones import diffusers_common

    monkeypatch.setattr(diffusers_common, "_WARNED", set())  # each padding warns once per process
    assert tiny.latent_frames(4) == tiny.latent_frames(5) == 2 and tiny.latent_frames(6) == 3
    with caplog.at_level("WARNING"):
        latents = tiny.encode(torch.zeros(1, 4, 3, 40, 32))
    assert latents.shape == (1, 16, 2, 48 // 8, 32 // 8)
    assert "4 frames to 5" in caplog.text and "40x32 to 48x32" in caplog.text and "data.num_frames=5" in caplog.text


def test_one_timestep_per_sample_and_a_clean_first_frame(tiny):
    torch.testing.assert_close(tiny.diffusers_timestep(torch.tensor([[1.0, 0.25, 0.25]])), torch.tensor([750.0]))
    with pytest.raises(ValueError, match="one time on all others"):
        tiny.diffusers_timestep(torch.tensor([[1.0, 0.25, 0.5]]))
    with pytest.raises(ValueError, match="t = 1 on the first latent frame"):
        tiny.diffusers_timestep(torch.tensor([[0.5, 0.5]]))


def test_one_adapter_step_equals_a_diffusers_scheduler_step_on_the_raw_model_output(tiny):
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=7.0)
    scheduler.set_timesteps(6)
    i = 2
    sigma, sigma_next = scheduler.sigmas[i], scheduler.sigmas[i + 1]
    t, t_next = diffusers_time.from_diffusers_sigma(sigma), diffusers_time.from_diffusers_sigma(sigma_next)
    x = torch.randn(1, 16, 3, 4, 2, generator=torch.Generator().manual_seed(1))
    text = tiny.encode_text(["pick up the cube"])
    times = torch.tensor([[1.0, float(t), float(t)]])
    with torch.no_grad():
        ours = flow.euler_step(x, tiny.velocity(x, times, text), t, t_next)
        # as diffusers' I2V pipeline calls it: one timestep, float mask, pooled CLIP, guidance x 1000
        raw = tiny.transformer(x, scheduler.timesteps[i].expand(1), text.tokens, text.mask.float(), text.pooled,
                               torch.tensor([6000.0]),
                               return_dict=False)[0]
    theirs = scheduler.step(raw[:, :, 1:], scheduler.timesteps[i], x[:, :, 1:]).prev_sample  # token_replace steps 1:
    torch.testing.assert_close(ours[:, :, 1:], theirs, atol=1e-4, rtol=1e-4)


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
    assert not torch.allclose(captured["latents"][0][0, :, 1:], captured["latents"][1][0, :, 1:])  # seeds differ


def test_i2v_13b_without_weights_says_what_folder_is_expected(tmp_path):
    with pytest.raises(ConfigError, match=r"transformer/.*vae/.*text_encoder/.*text_encoder_2/.*tokenizer/.*"
                                          r"tokenizer_2/.*preset=tiny"):
        HunyuanBackbone(preset="i2v_13b")
    with pytest.raises(ConfigError, match=r"does not exist.*preset=tiny"):
        HunyuanBackbone(preset="i2v_13b", pretrained=str(tmp_path / "nothing"))
    (tmp_path / "transformer").mkdir()
    with pytest.raises(ConfigError, match=r"lacks vae/, text_encoder/, text_encoder_2/, tokenizer/, tokenizer_2/"):
        HunyuanBackbone(preset="i2v_13b", pretrained=str(tmp_path))
    with pytest.raises(ConfigError, match="preset must be one of"):
        HunyuanBackbone(preset="huge")


def test_export_round_trips_and_a_local_folder_loads_offline_as_i2v_13b(tiny, tmp_path):
    tiny.export_transformer(tmp_path / "transformer")
    assert (tmp_path / "transformer/diffusion_pytorch_model.safetensors").is_file()
    loaded = load_diffusers_model(HunyuanVideoTransformer3DModel, tmp_path / "transformer", torch.float32)
    for key, value in tiny.transformer.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    for name in ("vae", "text_encoder", "text_encoder_2", "tokenizer", "tokenizer_2"):
        getattr(tiny, name).save_pretrained(tmp_path / name)
    backbone = HunyuanBackbone(preset="i2v_13b", pretrained=str(tmp_path), max_text_tokens=128)
    x, times = torch.randn(1, 16, 2, 4, 2), torch.tensor([[1.0, 0.4]])
    with torch.no_grad():
        torch.testing.assert_close(backbone.velocity(x, times, backbone.encode_text(["open the box"])),
                                   tiny.velocity(x, times, tiny.encode_text(["open the box"])))
