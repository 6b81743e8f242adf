"""The tiny DiT and the shared video LightningModule: it learns, samples, and keeps the first frame."""

import pytest
import torch

from vidar.backbones.tiny_dit import TinyDiT
from vidar.embodiment import get_embodiment
from vidar.data.observation import aggregate, build_prompt
from vidar.data.synthetic import make_synthetic_episode
from vidar.errors import ConfigError
from vidar.video.module import VideoDiffusionModule

SPEC = get_embodiment("aloha")


def tiny_module(**kwargs) -> VideoDiffusionModule:
    backbone = TinyDiT(dim=64, depth=2, heads=4, text_dim=32, text_layers=1, patch_size=(1, 4, 4))
    return VideoDiffusionModule(backbone, **kwargs)


def one_clip(seed: int = 0) -> tuple[torch.Tensor, str]:
    episode = make_synthetic_episode(seed, 40)
    frames = aggregate({k: v[::10][:4] for k, v in episode.views.items()}, SPEC, 48, 32)
    video = torch.from_numpy(frames).permute(0, 3, 1, 2).float()[None] / 127.5 - 1
    return video, build_prompt(SPEC, episode.instruction)


def test_tiny_dit_overfits_one_clip_and_the_sampler_lands_on_it():
    torch.manual_seed(0)
    video, prompt = one_clip()
    module = tiny_module(text_dropout=0.0, timestep_sampler="uniform")
    batch, prompts = video.repeat(8, 1, 1, 1, 1), [prompt] * 8
    probe_t, probe_noise = torch.linspace(0.1, 0.9, 8), torch.randn(8, 3, 4, 48, 32)
    with torch.no_grad():
        before = module.flow_loss(batch, prompts, t=probe_t, noise=probe_noise).item()
    optimizer = torch.optim.AdamW(module.backbone.parameters(), lr=1e-3)
    for _ in range(400):
        loss = module.flow_loss(batch, prompts)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        after = module.flow_loss(batch, prompts, t=probe_t, noise=probe_noise).item()
    assert after < before / 10, (before, after)

    module.eval()
    sample = module.generate(video[:, 0], [prompt], num_frames=4, seeds=[0], steps=10, guidance_scale=1.0)[0, 0]
    assert ((sample - video[0]) ** 2).mean() < 0.05 * ((torch.randn_like(video[0]) - video[0]) ** 2).mean()


def test_generation_keeps_the_first_frame_and_returns_k_candidates_per_prompt():
    module = tiny_module().eval()
    first = torch.rand(2, 3, 48, 32) * 2 - 1
    videos = module.generate(first, ["a", "b"], num_frames=4, seeds=[0, 1, 2], steps=2)
    assert videos.shape == (2, 3, 4, 3, 48, 32)
    for k in range(3):
        torch.testing.assert_close(videos[:, k, 0], first)
    assert not torch.equal(videos[0, 0, 1:], videos[0, 1, 1:])  # different seeds, different futures


def test_generation_is_reproducible_by_seed_and_guidance_changes_it():
    torch.manual_seed(0)
    module = tiny_module().eval()
    for p in module.backbone.final.parameters():  # leave zero init so text and guidance matter
        torch.nn.init.normal_(p, std=0.05)
    first = torch.zeros(1, 3, 48, 32)
    a = module.generate(first, ["x"], num_frames=4, seeds=[7], steps=2, guidance_scale=3.0)
    b = module.generate(first, ["x"], num_frames=4, seeds=[7], steps=2, guidance_scale=3.0)
    c = module.generate(first, ["x"], num_frames=4, seeds=[7], steps=2, guidance_scale=1.0)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_conditioning_frames_stay_out_of_the_loss():
    module = tiny_module()
    video, prompt = one_clip()
    noise = torch.randn(1, 3, 4, 48, 32)
    t = torch.tensor([0.5])
    base = module.flow_loss(video, [prompt], t=t, noise=noise)
    changed = noise.clone()
    changed[:, :, 0] += 10.0  # noise on the conditioning frame is never used
    torch.testing.assert_close(module.flow_loss(video, [prompt], t=t, noise=changed), base)


def test_text_dropout_rate_matches_the_config():
    torch.manual_seed(0)
    dropped = tiny_module(text_dropout=0.25).drop_text(["task"] * 4000)
    assert abs(dropped.count("") / 4000 - 0.25) < 0.03
    assert tiny_module(text_dropout=0.0).drop_text(["task"] * 100) == ["task"] * 100


def test_text_encoder_output_depends_on_the_prompt_and_keeps_the_task_words():
    backbone = TinyDiT(dim=32, depth=1, heads=2, text_dim=16, text_layers=1)
    long_prefix = build_prompt(SPEC, "")
    a = backbone.encode_text([long_prefix + "pick the cube"]).tokens
    b = backbone.encode_text([long_prefix + "open the drawer"]).tokens
    assert not torch.allclose(a, b)  # the task at the end survives truncation


def test_patch_size_that_does_not_divide_the_frame_is_a_clear_error():
    backbone = TinyDiT(dim=32, depth=1, heads=2, text_dim=16, text_layers=1, patch_size=(1, 8, 8))
    x = torch.zeros(1, 3, 2, 20, 16)
    with pytest.raises(ConfigError, match="patch_size"):
        backbone.velocity(x, torch.ones(1, 2), backbone.encode_text(["a"]))


def test_x_prediction_turns_the_data_estimate_into_a_velocity():
    x = torch.randn(2, 3, 4, 48, 32)
    t = torch.tensor([[1.0, 0.5, 0.5, 0.5], [1.0, 0.9, 0.99, 0.0]])
    kwargs = dict(dim=32, depth=1, heads=2, text_dim=16, text_layers=1, patch_size=(1, 4, 4))
    for prediction in ("x", "v"):
        backbone = TinyDiT(prediction=prediction, **kwargs)  # zero-initialised output layer: network output 0
        v = backbone.velocity(x, t, backbone.encode_text(["a", "b"]))
        if prediction == "v":
            assert torch.equal(v, torch.zeros_like(x))
        else:
            expected = -x / (1 - t).clamp_min(0.05)[:, None, :, None, None]
            torch.testing.assert_close(v, expected)
    with pytest.raises(ConfigError, match="prediction"):
        TinyDiT(prediction="eps", **kwargs)


def test_imagined_frame_error_is_per_generated_frame_and_exact_on_known_differences():
    from vidar.video.metrics import imagined_frame_error

    real = torch.zeros(2, 4, 3, 8, 8)
    imagined = real.clone()
    imagined[:, 0] = 1.0  # the conditioning frame is not judged
    imagined[:, 2] = 0.2  # off by 0.1 of the full range everywhere: L1 0.1, PSNR 20 dB
    error = imagined_frame_error(real, imagined)
    assert len(error["l1"]) == 3
    torch.testing.assert_close(torch.tensor(error["l1"]), torch.tensor([0.0, 0.1, 0.0]))
    torch.testing.assert_close(torch.tensor(error["psnr"]), torch.tensor([100.0, 20.0, 100.0]))
    with pytest.raises(ValueError, match="must both be"):
        imagined_frame_error(real, imagined[:, :3])


def test_validation_logs_the_imagined_frames_error_against_the_real_ones(compose_config, tmp_path):
    import json

    from vidar.commands.train import train

    train(compose_config("target=video", "stage=[finetune]", "video.val_samples=1"), tmp_path)
    written = sorted((tmp_path / "video/finetune/samples").glob("step*_error.json"))
    assert written, "no imagined-frame error written"
    error = json.loads(written[-1].read_text())
    assert len(error["psnr"]) == 3 and all(0 < p <= 100 for p in error["psnr"])  # 4-frame clips: 3 imagined
    logged = next((tmp_path / "video/finetune").rglob("metrics.csv")).read_text().splitlines()[0]
    assert "val/imagined_psnr" in logged and "val/imagined_l1" in logged
