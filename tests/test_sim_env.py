"""AlohaSim and scene randomisation: seeding, rendering on request, action checks, splits."""

from __future__ import annotations

import logging
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gym_aloha.constants import ASSETS_DIR  # noqa: E402

from vidar.errors import ConfigError, DataError  # noqa: E402
from vidar.sim import CAMERAS, SPLITS, AlohaSim, apply_scene, sample_scene  # noqa: E402
from vidar.sim.scene import CAMERA_JITTER_M, FOVY_JITTER_DEG, NUM_DISTRACTORS  # noqa: E402

H, W = 48, 64


@pytest.fixture(scope="module")
def cube_sim():
    """One small transfer-cube sim shared by the cheap tests."""
    sim = AlohaSim("transfer_cube", height=H, width=W)
    yield sim
    sim.close()


def test_reset_is_reproducible_by_seed_and_seeds_move_the_object(cube_sim):
    first = cube_sim.reset(3)
    cube_a = cube_sim.physics.data.qpos[16:19].copy()
    again = AlohaSim("transfer_cube", height=H, width=W).reset(3)
    np.testing.assert_array_equal(first.qpos, again.qpos)
    for cam in CAMERAS:
        assert first.images[cam].shape == (H, W, 3) and first.images[cam].dtype == np.uint8
        np.testing.assert_array_equal(first.images[cam], again.images[cam])
    other = cube_sim.reset(4)
    assert np.linalg.norm(cube_sim.physics.data.qpos[16:19] - cube_a) > 1e-3
    assert not np.array_equal(other.images["top"], first.images["top"])
    assert cube_sim.seed == 4 and cube_sim.task == "transfer_cube" and "red cube" in cube_sim.instruction


def test_step_without_render_renders_nothing_and_is_faster(cube_sim, monkeypatch):
    obs = cube_sim.reset(0, render=False)
    assert obs.images == {}
    action = obs.qpos.copy()
    calls = []
    real_render = mujoco.Renderer.render
    monkeypatch.setattr(mujoco.Renderer, "render", lambda self, *a, **k: calls.append(1) or real_render(self, *a, **k))
    start = time.perf_counter()
    for _ in range(5):
        assert cube_sim.step(action, render=False).images == {}
    blind = time.perf_counter() - start
    assert calls == []
    start = time.perf_counter()
    for _ in range(5):
        images = cube_sim.step(action, render=True).images
    rendered = time.perf_counter() - start
    assert sorted(images) == sorted(CAMERAS) and len(calls) == 5 * len(CAMERAS)
    assert blind < rendered
    assert cube_sim.steps == 10


def test_nan_action_raises_data_error_naming_step_and_indices(cube_sim):
    obs = cube_sim.reset(0, render=False)
    cube_sim.step(obs.qpos, render=False)
    bad = obs.qpos.astype(np.float64)
    bad[[2, 9]] = [np.nan, np.inf]
    with pytest.raises(DataError, match=r"step 1 .*indices \[2, 9\]"):
        cube_sim.step(bad, render=False)
    with pytest.raises(DataError, match="14 numbers"):
        cube_sim.step(np.zeros(7), render=False)


def test_out_of_range_action_is_clipped_counted_and_logged_once(cube_sim, caplog):
    obs = cube_sim.reset(0, render=False)
    action = obs.qpos.astype(np.float64)
    action[0], action[6] = 10.0, 1.5
    with caplog.at_level(logging.WARNING, logger="vidar.sim.env"):
        for _ in range(3):
            cube_sim.step(action, render=False)
        waist_ctrl = float(cube_sim.physics.data.ctrl[0])
        cube_sim.step(obs.qpos, render=False)
        gripper_only = obs.qpos.astype(np.float64)
        gripper_only[13] = -0.2
        cube_sim.step(gripper_only, render=False)
    assert cube_sim.clipped_steps == 4
    assert cube_sim.clipped_arm_steps == 3
    assert len([r for r in caplog.records if "clipped" in r.getMessage()]) == 1
    waist_limit = cube_sim.physics.model.jnt_range[0, 1]
    assert cube_sim.action_high[0] == pytest.approx(waist_limit) and cube_sim.action_high[6] == 1.0
    assert waist_ctrl == pytest.approx(waist_limit)
    cube_sim.reset(1, render=False)
    assert cube_sim.clipped_steps == 0 and cube_sim.clipped_arm_steps == 0


def test_unknown_task_split_or_camera_raises_config_error_listing_the_choices():
    with pytest.raises(ConfigError, match="transfer_cube, insertion"):
        AlohaSim("stack_blocks")
    with pytest.raises(ConfigError, match=", ".join(SPLITS)):
        AlohaSim("insertion", split="night")
    with pytest.raises(ConfigError, match="top, left_wrist, right_wrist"):
        AlohaSim("insertion", cameras=("front",))


def test_clean_split_matches_gym_aloha_physics_and_look(cube_sim):
    from gym_aloha.env import AlohaEnv

    env = AlohaEnv("transfer_cube")
    env.reset(seed=7)
    obs = cube_sim.reset(7, render=False)
    action = obs.qpos.astype(np.float64)
    action[[1, 8]] += 0.2
    for _ in range(3):
        env.step(action)
        cube_sim.step(action, render=False)
    np.testing.assert_array_equal(cube_sim.physics.data.qpos, env._env.physics.data.qpos)
    reference = mujoco.MjModel.from_xml_path(str(ASSETS_DIR / "bimanual_viperx_transfer_cube.xml"))
    reference.vis.quality.shadowsize = 1024  # what AlohaSim uses at this frame size
    data = mujoco.MjData(reference)
    data.qpos[:] = cube_sim.physics.data.qpos
    mujoco.mj_forward(reference, data)
    with mujoco.Renderer(reference, H, W) as renderer:
        ours = cube_sim.render()
        for cam in CAMERAS:
            renderer.update_scene(data, camera=cam)
            np.testing.assert_array_equal(ours[cam], renderer.render())


def test_randomized_and_unseen_splits_differ_from_clean_and_are_reproducible():
    tops = {}
    for split in SPLITS:
        sim = AlohaSim("insertion", split=split, height=H, width=W, cameras=("top",))
        first = sim.reset(5).images["top"]
        sim.reset(6)
        again = sim.reset(5).images["top"]
        np.testing.assert_array_equal(first, again)
        tops[split] = first
        sim.close()
    for split in ("randomized", "unseen_background"):
        assert np.abs(tops[split].astype(int) - tops["clean"].astype(int)).mean() > 5


def test_apply_scene_is_idempotent_and_clean_restores_the_look(cube_sim):
    clean = cube_sim.reset(2).images
    apply_scene(cube_sim.physics, sample_scene("randomized", 11))
    assert not np.array_equal(cube_sim.render()["top"], clean["top"])
    apply_scene(cube_sim.physics, sample_scene("clean", 2))
    restored = cube_sim.render()
    for cam in CAMERAS:
        np.testing.assert_array_equal(restored[cam], clean[cam])


def test_scene_sampling_is_deterministic_and_palettes_are_disjoint():
    seeds = range(300)
    randomized = [sample_scene("randomized", s) for s in seeds]
    unseen = [sample_scene("unseen_background", s) for s in seeds]
    clean = sample_scene("clean", 0)
    assert sample_scene("randomized", 9) == randomized[9] and randomized[9] != randomized[10]

    def looks(params):
        return {("table", p.table_rgba) for p in params} | {("floor", p.floor_rgba) for p in params}

    def textures(params):
        return {p.table_texture for p in params} | {p.floor_texture for p in params}

    assert not looks(randomized) & looks(unseen)
    assert not looks(unseen) & looks([clean]) and not looks(randomized) & looks([clean])
    assert not textures(randomized) & textures(unseen)
    assert len(looks(randomized)) > 4 and len(looks(unseen)) > 4
    assert all(not p.distractors and not p.camera_offset and p.light_diffuse == clean.light_diffuse for p in unseen)
    counts = {len(p.distractors) for p in randomized}
    assert counts == set(range(NUM_DISTRACTORS + 1))
    for p in randomized:
        assert max(np.linalg.norm(off) for _, off in p.camera_offset) <= CAMERA_JITTER_M + 1e-12
        assert max(abs(d) for _, d in p.fovy_offset) <= FOVY_JITTER_DEG
        for d in p.distractors:
            assert not (-0.25 < d.pos[0] < 0.25 and 0.35 < d.pos[1] < 0.65), "distractor in the workspace"
    assert clean.floor_rgba is None and not clean.distractors and not clean.camera_offset
