"""The IDM trained on the demonstrations' clips as a trained video model re-imagines them (idm.train.reimagined)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from vidar.commands.train import train
from vidar.data.augment import plain_dataset
from vidar.data.clips import FrameDataset
from vidar.data.datamodule import FrameDataModule
from vidar.data.formats import open_episodes
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError, DataError
from vidar.idm.reimagined import Reimagining, ReimaginedFrames, check_config
from vidar.stages.idm import load_reimagining, require_video_run
from vidar.video import flow
from vidar.backbones.tiny_dit import TinyDiT
from vidar.video.pipeline import VideoPipeline


def tiny_dit() -> TinyDiT:
    torch.manual_seed(0)
    return TinyDiT(dim=32, depth=1, heads=2, patch_size=(1, 4, 4), text_dim=16, text_layers=1).eval()


def test_a_sampler_started_part_way_finishes_what_the_full_run_would():
    target = torch.randn(3, 4, 5, 6)
    noise = flow.seeded_noise(target.shape, seeds=[1, 2])

    def oracle(x, t):  # the straight line towards the known target
        return (target - x) / (1 - flow._broadcast(t, x))

    for name in ("euler", "unipc"):
        start = flow.interpolate(noise, target.expand_as(noise), torch.full((2,), flow.start_time(10, 3.0, 6)))
        sample = flow.sampler(name)(oracle, start, steps=10, shift=3.0, start_step=6)
        torch.testing.assert_close(sample, target.expand_as(sample), atol=1e-4, rtol=1e-4)

    seen = []

    def recording(x, t):  # any velocity field: Euler from the full run's step-4 sample repeats its last 6 steps
        seen.append(x.clone())
        return torch.sin(3 * x) + flow._broadcast(t, x)

    full = flow.euler_sample(recording, noise, steps=10, shift=3.0)
    part = flow.euler_sample(recording, seen[4], steps=10, shift=3.0, start_step=4)
    torch.testing.assert_close(part, full)
    assert flow.start_time(10, 3.0, 0) == 0.0 and 0 < flow.start_time(10, 3.0, 4) < flow.start_time(10, 3.0, 9) < 1
    with pytest.raises(ConfigError, match=r"start_step=10 must be in \[0, steps=10\)"):
        flow.euler_sample(recording, noise, steps=10, start_step=10)


def test_reimagining_noises_the_clip_to_the_strengths_start_time_and_keeps_the_first_frame():
    pipeline = VideoPipeline(tiny_dit(), steps=10, guidance_scale=2.0, shift=3.0)
    g = torch.Generator().manual_seed(0)
    clips = torch.rand(3, 4, 3, 36, 32, generator=g) * 2 - 1
    prompts = ["task"] * 3
    out = {s: pipeline.reimagine(clips, prompts, s, seeds=[0, 1, 2]) for s in (0.2, 0.5, 1.0)}
    assert out[0.5].shape == clips.shape and out[0.5].min() >= -1 and out[0.5].max() <= 1
    torch.testing.assert_close(out[0.5][:, 0], clips[:, 0], atol=1e-5, rtol=0)  # the real first frame conditions
    alone = pipeline.reimagine(clips[1:2], prompts[:1], 0.5, seeds=[1])  # one seed per clip, batch-independent
    torch.testing.assert_close(alone[0], out[0.5][1], atol=1e-5, rtol=1e-4)

    still = VideoPipeline(tiny_dit(), steps=10, guidance_scale=1.0, shift=3.0, sampler="euler")
    still.backbone.velocity = lambda x, t, text: torch.zeros_like(x)  # nothing moves: the start sample comes out
    for strength, steps_run in ((0.2, 2), (0.5, 5), (1.0, 10)):
        t0 = flow.start_time(10, 3.0, 10 - steps_run)
        noise = flow.seeded_noise((3, 4, 36, 32), [0, 1, 2])  # the tiny DiT's latents: [B, C, T, H, W]
        expected = (t0 * clips + (1 - t0) * noise.movedim(1, 2)).clamp(-1, 1)
        torch.testing.assert_close(still.reimagine(clips, prompts, strength, seeds=[0, 1, 2])[:, 1:], expected[:, 1:],
                                   atol=1e-5, rtol=1e-4)
    with pytest.raises(ConfigError, match=r"strength=0.01 must be in \(0, 1\] and leave at least one of the 10"):
        pipeline.reimagine(clips, prompts, 0.01, seeds=[0, 1, 2])
    with pytest.raises(ConfigError, match="3 prompts and 2 seeds for 3 clips"):
        pipeline.reimagine(clips, prompts, 0.5, seeds=[0, 1])


class _Mirror:
    """A stand-in video model whose re-imagined clip is the real one mirrored left to right, frame by frame, so
    each stored frame's re-imagined version is known."""

    uses_state = False
    backbone = torch.nn.Identity()

    def __init__(self) -> None:
        self.calls = []

    def reimagine(self, clips, prompts, strength, seeds):
        self.calls.append((clips.shape, list(prompts), strength, list(seeds)))
        return clips.flip(-1)


def _reimagining(pipeline, num_frames=4, fps=10.0, probability=1.0, height=48, width=32) -> Reimagining:
    return Reimagining(pipeline, num_frames, fps, height, width, probability, strength=0.5, batch_size=3, seed=7)


def test_clips_cover_every_frame_but_each_series_first():
    r = _reimagining(_Mirror(), num_frames=8, fps=5.0)
    for steps in (80, 79, 17, 16):
        starts = r.clip_starts(steps, 2)
        covered = {s + 2 * j for s in starts for j in range(1, 8)}
        assert covered == set(range(steps)) - {0, 1}, steps
        assert all(s + 14 <= steps - 1 for s in starts)
    assert r.clip_starts(80, 2)[:6] == [0, 14, 28, 42, 56, 64]  # back to back, the last one ending on frame 78
    assert r.clip_starts(15, 2) == [0]  # the odd series (1..13) is shorter than a clip: left rendered
    with pytest.raises(DataError, match=r"stored at 25 fps, which is not a whole multiple of the video model's 10 fps"):
        r_10 = _reimagining(_Mirror(), fps=10.0)
        r_10.frame_step(25.0, "ep")


def test_each_training_frame_takes_its_own_reimagined_version(tmp_path):
    root = tmp_path / "demos"
    ensure_synthetic_dataset(root, episodes=2, num_steps=40, seed=3, height=48, width=32)  # stored at 50 Hz
    plain = FrameDataset(open_episodes(root), 48, 32, stride=2)
    mirror = _Mirror()
    wrapped = _reimagining(mirror).wrap(plain)  # clips of 4 frames at 10 fps: every 5th stored frame
    assert not mirror.calls
    with pytest.raises(RuntimeError, match=r"prepare\(\) re-imagines the clips"):
        wrapped[0]
    wrapped.prepare()
    wrapped.prepare()  # once only
    assert isinstance(wrapped, ReimaginedFrames) and plain_dataset(wrapped) is plain
    assert all(shape[1:] == (4, 3, 48, 32) and strength == 0.5 for shape, _, strength, _ in mirror.calls)
    seeds = [s for *_, call_seeds in mirror.calls for s in call_seeds]
    assert seeds == list(range(7, 7 + len(seeds)))  # one seed per clip, from the configured one
    assert all("The whole scene" in p for _, prompts, _, _ in mirror.calls for p in prompts)  # the episodes' prompts
    # stride 2 keeps the even stored frames; the series starting at 0, 2 and 4 are clips' first frames only
    assert int(wrapped.available.sum()) == len(plain) - 2 * 3
    for index in range(len(plain)):
        episode, t = plain.items[index]
        real = plain[index]["frame"]
        frame = wrapped[index]["frame"]
        if t in (0, 2, 4):
            assert not wrapped.available[index] and torch.equal(frame, real), (episode, t)
        else:
            torch.testing.assert_close(frame, real.flip(-1), atol=1 / 127.5, rtol=0)

    half = _reimagining(_Mirror(), probability=0.5).wrap(plain)
    half.prepare()
    torch.manual_seed(0)
    changed = [not torch.equal(half[i]["frame"], plain[i]["frame"]) for i in range(len(plain))]
    assert 0.25 * len(plain) < sum(changed) < 0.75 * len(plain)

    with pytest.raises(ConfigError, match=r"the IDM trains on 48x32 frames but the video model .* makes 36x32"):
        _reimagining(_Mirror(), height=36).wrap(plain).prepare()


def test_the_config_is_checked_with_the_fix(tmp_path):
    check_config(None)
    check_config({"probability": 0.0, "run": None})
    assert load_reimagining({"probability": 0.0}) is None
    with pytest.raises(ConfigError, match=r"unknown keys \['noise'\]"):
        check_config({"probability": 0.5, "noise": 1})
    with pytest.raises(ConfigError, match=r"probability=1.5 must be in \(0, 1\]"):
        check_config({"probability": 1.5, "strength": 0.5, "run": "x"})
    with pytest.raises(ConfigError, match=r"strength=0.0 must be in \(0, 1\]"):
        check_config({"probability": 0.5, "strength": 0.0, "run": "x"})
    with pytest.raises(ConfigError, match="needs `run`, a run folder with a trained video model"):
        check_config({"probability": 0.5, "strength": 0.5, "run": None})
    with pytest.raises(ConfigError, match="is not a vidar run folder"):
        require_video_run({"probability": 0.5, "strength": 0.5, "run": str(tmp_path)})


def test_an_idm_trains_on_a_tiny_runs_reimagined_clips(compose_config, tiny_run, tmp_path, caplog):
    cfg = compose_config("target=idm", f"idm.train.reimagined.run={tiny_run}", "idm.train.reimagined.probability=1.0",
                         "idm.train.reimagined.strength=0.5")
    loaded = load_reimagining(cfg.idm.train.reimagined)
    assert loaded.pipeline.steps == 2 and loaded.num_frames == 4  # the run's sampling and clips
    data = FrameDataModule([{"root": cfg.data.root}], 48, 32, batch_size=4, stride=4, train_wrapper=loaded.wrap)
    data.setup("fit")
    wrapped = data.train_sets[0]
    wrapped.prepare()
    real = plain_dataset(wrapped)
    row = int(np.flatnonzero(wrapped.available.numpy())[0])
    assert not torch.equal(wrapped[row]["frame"], real[row]["frame"])  # the tiny model's rendering, not the frame

    with caplog.at_level(logging.INFO, logger="vidar.idm.reimagined"):
        summary = train(cfg, tmp_path / "run")
    assert (tmp_path / "run" / "idm" / "weights.safetensors").is_file() and summary["idm"]
    assert any("re-imagined" in r.getMessage() and "training frames" in r.getMessage() for r in caplog.records)

    missing = compose_config("target=idm", f"idm.train.reimagined.run={tmp_path / 'run'}",
                             "idm.train.reimagined.probability=1.0")
    with pytest.raises(ConfigError, match="holds neither weights.safetensors nor"):  # that run has an IDM, no G
        train(missing, tmp_path / "other")
