"""The Vidar policy pi = I o G: the sampling pipeline, frame times, planning modes and `eval policy=vidar`."""

from __future__ import annotations

import json

import lightning as L  # noqa: F401  (first: triton before MuJoCo's GL, see vidar/sim/__init__.py)
import numpy as np
import pytest
import torch

from vidar.backbones.tiny_dit import TinyDiT
from vidar.data.clips import clip_frame_times
from vidar.errors import ConfigError
from vidar.policies.frames import smooth_over_frames, steps_of, to_control_rate
from vidar.policies.vidar import VidarPolicy
from vidar.rerank.heuristic import HeuristicReranker
from vidar.sim.evaluate import evaluate_policy
from vidar.video import flow
from vidar.video.pipeline import VideoPipeline


def tiny_dit() -> TinyDiT:
    """A tiny DiT whose zero-initialised layers (adaLN-zero modulations, the output) are random, as after training:
    otherwise it predicts the data 0 whatever its input, and every seed samples the same video."""
    torch.manual_seed(0)
    model = TinyDiT(dim=32, depth=1, heads=2, patch_size=(1, 4, 4), text_dim=16, text_layers=1)
    for name, parameter in model.named_parameters():
        if "modulation" in name or name.startswith("final."):
            torch.nn.init.normal_(parameter, std=0.05)
    return model.eval()


def test_k_seeds_give_k_different_videos_and_a_candidate_does_not_depend_on_k_or_max_batch():
    pipeline = VideoPipeline(tiny_dit(), steps=3, guidance_scale=2.0, shift=3.0)
    first = torch.rand(1, 3, 36, 32) * 2 - 1
    three = pipeline(first, ["task"], num_frames=4, seeds=[0, 1, 2])
    assert three.shape == (1, 3, 4, 3, 36, 32)
    assert not torch.allclose(three[0, 0], three[0, 1]) and not torch.allclose(three[0, 1], three[0, 2])
    one = pipeline(first, ["task"], num_frames=4, seeds=[1])  # K = 1 is plain sampling of that seed
    torch.testing.assert_close(one[0, 0], three[0, 1], atol=1e-5, rtol=1e-4)
    pipeline.max_batch = 2  # two network rows: one candidate (with its unconditional twin) per call
    assert pipeline.candidates_per_batch(3) == 1
    torch.testing.assert_close(pipeline(first, ["task"], num_frames=4, seeds=[0, 1, 2]), three, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(three[0, :, 0], first.expand(3, -1, -1, -1), atol=1e-5, rtol=0)  # frame 0 kept


def test_stochastic_sampling_is_seeded_per_candidate_and_needs_euler():
    """eta > 0: a candidate's step noise comes from its own seed, so it does not depend on K or max_batch, repeats
    exactly, and differs from the ODE's sample of the same seed; a deterministic sampler refuses eta."""
    first = torch.rand(1, 3, 36, 32) * 2 - 1
    ode = VideoPipeline(tiny_dit(), steps=4, guidance_scale=2.0, shift=3.0)(first, ["task"], num_frames=4, seeds=[0, 1])
    pipeline = VideoPipeline(tiny_dit(), steps=4, guidance_scale=2.0, shift=3.0, eta=1.0)
    two = pipeline(first, ["task"], num_frames=4, seeds=[0, 1])
    assert not torch.allclose(two[0, 1], ode[0, 1], atol=1e-3)
    one = pipeline(first, ["task"], num_frames=4, seeds=[1])
    torch.testing.assert_close(one[0, 0], two[0, 1], atol=1e-5, rtol=1e-4)
    pipeline.max_batch = 2
    torch.testing.assert_close(pipeline(first, ["task"], num_frames=4, seeds=[0, 1]), two, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(two[0, :, 0], first.expand(2, -1, -1, -1), atol=1e-5, rtol=0)  # frame 0 kept
    with pytest.raises(ConfigError, match="sampler 'unipc' is deterministic"):
        VideoPipeline(tiny_dit(), sampler="unipc", eta=0.5)


def test_unipc_and_euler_land_on_the_data_with_an_oracle_velocity():
    """Data ~ N(2, 0.5^2): the exact flow maps noise z to 2 + 0.5 z; UniPC (second order) gets closer than Euler."""
    mu, s = 2.0, 0.5
    noise = torch.randn(4, 3, 6, 5, generator=torch.Generator().manual_seed(0))

    def oracle(x, t):
        t = t.reshape(-1, *[1] * (x.dim() - 1))
        var = t**2 * s**2 + (1 - t) ** 2
        return mu + (t * s**2 - (1 - t)) * (x - t * mu) / var

    target = mu + s * noise
    errors = {name: (flow.sampler(name)(oracle, noise, steps=20, shift=3.0) - target).abs().max().item()
              for name in flow.SAMPLERS}
    assert errors["unipc"] < 0.06 and errors["unipc"] < errors["euler"] / 3
    assert (flow.sampler("euler")(oracle, noise, steps=200, shift=1.0) - target).abs().max() < 0.02
    with pytest.raises(ConfigError, match="unknown sampler 'ddim'; choose one of: euler, unipc"):
        flow.sampler("ddim")


def test_frame_times_and_50_hz_interpolation_for_integer_and_non_integer_ratios():
    times = clip_frame_times(3, 10.0)  # 0, 0.1, 0.2 s: 5 control steps per frame
    plan = to_control_rate(np.array([[0.0], [1.0], [3.0]]), times)
    np.testing.assert_allclose(plan[:, 0], [0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.4, 1.8, 2.2, 2.6, 3.0], atol=1e-6)
    times = clip_frame_times(3, 8.0)  # 0, 0.125, 0.25 s: 6.25 steps per frame
    plan = to_control_rate(np.array([[0.0], [1.0], [2.0]]), times)
    assert len(plan) == 13 and steps_of(2, 8.0) == 12
    np.testing.assert_allclose(plan[:, 0], np.arange(13) / 50 * 8, atol=1e-6)  # linear in time, any ratio


def test_smoothing_over_frames_averages_independent_errors_and_keeps_a_steady_motion_inside_the_clip():
    ramp = np.stack([np.arange(8.0), 2 * np.arange(8.0)], axis=1)  # a motion at constant speed, 2 joints
    np.testing.assert_array_equal(smooth_over_frames(ramp, 1), ramp)
    three = smooth_over_frames(ramp, 3)
    np.testing.assert_allclose(three[1:-1], ramp[1:-1], atol=1e-6)  # unchanged inside the clip
    np.testing.assert_allclose(three[[0, -1]], [[0.5, 1.0], [6.5, 13.0]], atol=1e-6)  # the ends: the frames there are
    np.testing.assert_allclose(smooth_over_frames(ramp, 5)[2], [2.0, 4.0], atol=1e-6)
    noise = np.random.default_rng(0).normal(size=(4000, 1))  # errors independent from frame to frame
    assert 0.30 < smooth_over_frames(noise, 3)[1:-1].var() / noise.var() < 0.37  # about a third of the variance
    for window in (0, 2, -3):
        with pytest.raises(ConfigError, match=f"policy.smooth_frames must be an odd positive number.*got {window}"):
            smooth_over_frames(ramp, window)


class FakePipeline:
    """Stands in for G: counts plans, returns K videos that brighten over time (candidate k by k)."""

    def __init__(self) -> None:
        self.calls, self.backbone = [], torch.nn.Linear(1, 1)

    def __call__(self, first, prompts, num_frames, seeds):
        self.calls.append(list(seeds[0]))  # one list of K seeds per first frame
        k = len(seeds[0])
        ramp = torch.linspace(0, 1, num_frames)[None, :, None, None, None]
        videos = first[:, None, None] * 0 + ramp * torch.arange(1, k + 1).view(k, 1, 1, 1, 1) / k - 0.5
        return videos.expand(1, k, num_frames, *first.shape[1:]).clone().clamp(-1, 1)


def hold_pose(video: torch.Tensor) -> torch.Tensor:
    """A stand-in IDM: the home pose of both arms for every frame."""
    pose = torch.tensor([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 1.0] * 2)
    return pose.expand(len(video), 14).clone()


@pytest.mark.parametrize("mode, replan_every, plans", [("open_loop", None, 3), ("receding_horizon", 2, 5)])
def test_open_loop_and_receding_horizon_plan_the_expected_number_of_times(mode, replan_every, plans, tmp_path):
    pipeline = FakePipeline()
    policy = VidarPolicy(pipeline, hold_pose, HeuristicReranker(), height=36, width=32, num_frames=5, fps=10.0,
                         candidates=3, mode=mode, replan_every=replan_every)
    # 5 frames at 10 Hz: open loop executes 4 frames (20 steps) a plan, receding horizon 2 frames (10 steps)
    results = evaluate_policy(policy, "transfer_cube", episodes=1, max_steps=50, camera_height=24, camera_width=32,
                              out_dir=tmp_path, video_episodes=1, video_stride=5, progress=False)
    assert len(pipeline.calls) == plans and all(len(seeds) == 3 for seeds in pipeline.calls)
    assert len({tuple(seeds) for seeds in pipeline.calls}) == plans  # fresh seeds every plan
    chunks = results["per_episode"][0]["policy"]["chunks"]
    assert len(chunks) == plans and all(len(c["scores"]) == 3 and 0 <= c["chosen"] < 3 for c in chunks)
    assert {"generation_s", "rerank_s", "decode_s", "total_s"} <= set(chunks[0])
    assert (tmp_path / "videos" / "episode_000_seed100000_candidates.mp4").is_file()


def test_the_policy_executes_the_smoothed_reads_of_its_imagined_frames():
    reads = torch.zeros(5, 14)
    reads[2, 0] = 1.0  # the IDM misreads one imagined frame: a spike on the first joint
    spiky = lambda video: reads.clone()  # noqa: E731
    frames = {"cam_high": np.zeros((24, 32, 3), np.uint8)}
    plans = {}
    for window in (1, 3):
        policy = VidarPolicy(FakePipeline(), spiky, None, height=36, width=32, num_frames=5, fps=10.0, candidates=1,
                             mode="open_loop", smooth_frames=window)
        plans[window] = policy.plan(frames, "task").actions[:, 0]
    assert plans[1].max() == pytest.approx(1.0) and plans[3].max() == pytest.approx(1 / 3)
    assert plans[3][[5, 15]] == pytest.approx([1 / 3, 1 / 3])  # frames 1 and 3 share the spike with frame 2
    with pytest.raises(ConfigError, match="policy.smooth_frames must be an odd positive number"):
        VidarPolicy(FakePipeline(), spiky, None, height=36, width=32, num_frames=5, fps=10.0, smooth_frames=2)


def test_the_none_reranker_makes_k_one(tmp_path):
    from vidar.rerank.none import NoReranker

    pipeline = FakePipeline()
    policy = VidarPolicy(pipeline, hold_pose, NoReranker(), height=36, width=32, num_frames=5, fps=10.0, candidates=4)
    assert policy.candidates == 1
    evaluate_policy(policy, "transfer_cube", episodes=1, max_steps=10, camera_height=24, camera_width=32, progress=False)
    assert pipeline.calls == [[1000 * 100000]]  # one candidate, seeded by the scene
    with pytest.raises(ConfigError, match="replan_every must be between 1 and num_frames - 1 = 4"):
        VidarPolicy(pipeline, hold_pose, None, height=36, width=32, num_frames=5, fps=10.0, replan_every=9)


def test_eval_policy_vidar_end_to_end_through_the_cli(run_cli, tiny_run, tmp_path):
    out = tmp_path / "eval"
    result = run_cli("eval", "policy=vidar", f"policy.run={tiny_run}", "reranker=action", "policy.candidates=2",
                     "policy.steps=2", "episodes=1", "max_steps=30", "camera_height=24", "camera_width=32", "video_episodes=1",
                     "progress=false", f"hydra.run.dir={out}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "vidar on transfer_cube/clean: success rate" in result.stdout
    results = json.loads((out / "results.json").read_text())
    info = results["per_episode"][0]["policy"]
    assert info["candidates"] == 2 and info["chunks"] and len(info["chunks"][0]["scores"]) == 2
    assert {"jerk", "limits", "score"} <= set(info["chunks"][0]["details"][0])
    assert sorted(p.name for p in (out / "videos").glob("*.mp4")) == [
        "episode_000_seed100000.mp4", "episode_000_seed100000_candidates.mp4"]


def test_generate_ranks_its_candidates_and_eval_names_a_missing_idm(run_cli, tiny_run, tmp_path):
    result = run_cli("generate", f"run={tiny_run}", "samples=3", "steps=2", f"hydra.run.dir={tmp_path / 'gen'}")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((tmp_path / "gen" / "generate.json").read_text())
    assert summary["reranker"] == "heuristic" and len(summary["scores"]) == 3
    assert summary["chosen"] == int(np.argmax(summary["scores"]))
    missing = run_cli("eval", "policy=vidar", f"policy.run={tiny_run}", f"policy.idm_run={tmp_path}", "episodes=1",
                      f"hydra.run.dir={tmp_path / 'e'}")
    assert missing.returncode == 2 and "holds no trained IDM" in missing.stderr


def test_policy_settings_take_their_defaults_from_the_yaml_and_refuse_unknown_keys_and_wrong_types():
    from omegaconf import OmegaConf

    from vidar.paths import config_dir
    from vidar.policies.vidar import VidarSettings

    shipped = OmegaConf.load(config_dir() / "policy" / "vidar.yaml")
    settings = VidarSettings.from_node({"reranker": {"name": "heuristic"}, "steps": 3})
    assert settings.mode == shipped.mode and settings.candidates == shipped.candidates and settings.steps == 3
    assert settings.reranker == {"name": "heuristic"} and settings.idm_precision == "32"
    assert VidarSettings.from_node({"candidates": 1}).reranker is None  # K = 1 ranks nothing
    with pytest.raises(ConfigError, match=r"no key\(s\) candidate; its keys are: name, run.*\(conf/policy/vidar.yaml\)"):
        VidarSettings.from_node({"candidate": 3, "reranker": {"name": "none"}})
    with pytest.raises(ConfigError, match="policy.candidates must be an int, got 'four'"):
        VidarSettings.from_node({"candidates": "four", "reranker": {"name": "none"}})
    with pytest.raises(ConfigError, match="K > 1 candidates needs policy.reranker"):
        VidarSettings.from_node({"candidates": 3})
    with pytest.raises(ConfigError, match="policy.mode must be one of open_loop, receding_horizon"):
        VidarSettings.from_node({"mode": "closed", "candidates": 1}).check_mode()
