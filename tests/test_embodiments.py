"""Any robot, not only ALOHA: embodiments from built-ins, plugins and LeRobot metadata; video, IDM and serving for them."""

from __future__ import annotations

import json
import logging

import h5py
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf, open_dict
from openpi_client.websocket_client_policy import WebsocketClientPolicy

import lerobot_fixtures as F
from vidar.commands.train import for_embodiment, train
from vidar.data.clips import ClipDataset, FrameDataset
from vidar.data.convert import SOURCE_EPISODES, convert
from vidar.data.datamodule import VideoDataModule
from vidar.data.episode import Episode
from vidar.data.formats import open_episodes
from vidar.data.hdf5 import write_episode
from vidar.data.observation import aggregate, build_prompt, layout
from vidar.embodiment import (
    ALOHA,
    ALOHA_REAL,
    camera_role,
    from_lerobot_info,
    get_embodiment,
    gripper_joint_to_position,
    gripper_position_to_joint,
    is_simulator,
    spec_from_dict,
)
from vidar.errors import ConfigError, DataError
from vidar.policies import EpisodeContext, build_policy, embodiment_of
from vidar.runs import load_idm, run_embodiment
from vidar.serve.messages import BadRequest, RequestReader
from vidar.serve.server import BackgroundServer, PolicyServer

SO101 = F.Robot(6, ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"],
                robot_type="so101_follower")
G1 = F.Robot(26, [f"kLeft{j}" for j in range(13)] + [f"kRight{j}" for j in range(13)], form="motors",
             robot_type="unitree_g1")
OPENPI = F.Robot(34, form="nested", robot_type="panda", state_key="state", action_key="actions")
SO101_CAMERAS = {"observation.images.front": (24, 32), "observation.images.wrist": (24, 32)}


@pytest.fixture(scope="module")
def so101(tmp_path_factory):
    """A 6-dim single-arm robot with `front` and `wrist` cameras at 30 fps (3 episodes)."""
    return F.write_v3(tmp_path_factory.mktemp("so101") / "ds", [30, 24, 30], SO101_CAMERAS, fps=30, robot=SO101)


@pytest.fixture(scope="module")
def g1(tmp_path_factory):
    """A 26-dim two-hand humanoid with one head camera (`cam_high`), names as {"motors": [...]}, v2.1."""
    root = tmp_path_factory.mktemp("g1") / "ds"
    F.write_v3(root, [20, 20], {"observation.images.cam_high": (24, 32)}, fps=30, robot=G1)
    return root


# --- specs -------------------------------------------------------------------------------------


def test_lerobot_metadata_gives_the_robot_its_cameras_signal_names_and_rate_in_every_names_form():
    for robot in (SO101, G1, OPENPI):
        features = F._features({"observation.images.top": (8, 8), "observation.images.left_wrist": (8, 8)}, 30, False,
                               "info", False, "libsvtav1", robot)
        spec = from_lerobot_info({"robot_type": robot.robot_type, "fps": 30, "features": features},
                                 state_key=robot.state_key, action_key=robot.action_key)
        assert spec.action_names == tuple(robot.names) and spec.state_dim == robot.dim and spec.control_hz == 30
        assert spec.camera_names == ("top", "left_wrist") and spec.name == f"lerobot:{robot.robot_type}"
        assert spec.cameras[1].movable and not spec.cameras[0].movable
    assert camera_role("cam_left_wrist") == ("a movable left arm camera", True)
    assert camera_role("observation.images.cam_high") == ("a fixed high camera", False)
    # cameras beyond the unified frame's three are left out, the overview first
    info = {"robot_type": "aloha", "fps": 50, "features": F._features(
        {f"observation.images.{k}": (8, 8) for k in ("cam_left_wrist", "cam_low", "cam_high", "cam_right_wrist")},
        50, False, "info", False, "libsvtav1", F.Robot(6))}
    assert from_lerobot_info(info).camera_names == ("cam_high", "cam_left_wrist", "cam_right_wrist")


def test_a_spec_survives_its_record_and_the_builtins_are_registered():
    spec = from_lerobot_info({"robot_type": "so101_follower", "fps": 30, "features": F._features(
        SO101_CAMERAS, 30, False, "info", False, "libsvtav1", SO101)})
    assert spec_from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert spec_from_dict(ALOHA_REAL.to_dict()) == ALOHA_REAL and type(spec_from_dict(ALOHA_REAL.to_dict())) is type(ALOHA_REAL)
    assert get_embodiment("aloha") is ALOHA and get_embodiment("aloha_real") is ALOHA_REAL
    assert is_simulator(ALOHA) and not is_simulator(ALOHA_REAL) and not is_simulator(spec)
    with pytest.raises(DataError, match="unknown embodiment 'ur5'.*aloha, aloha_real"):
        get_embodiment("ur5")
    with pytest.raises(DataError, match="6 cameras"):
        type(ALOHA)(name="x", robot="x", cameras=ALOHA.cameras * 2, action_names=("a",))


def test_tolerances_follow_the_spec_joints_and_gripper_range():
    assert ALOHA.tolerances.tolist() == [0.06] * 6 + [0.6] + [0.06] * 6 + [0.6]
    spec = from_lerobot_info({"robot_type": "so101_follower", "fps": 30, "features": F._features(
        SO101_CAMERAS, 30, False, "info", False, "libsvtav1", SO101)})
    assert spec.gripper_indices == (5,) and spec.tolerances[5] == pytest.approx(0.6)


# --- openpi's real ALOHA conventions -------------------------------------------------------------


def test_real_aloha_grippers_follow_openpis_own_numbers():
    # openpi src/openpi/policies/aloha_policy.py: _gripper_to_angular(0, 0.5, 1) = -1.0799, -0.1401, 0.9457;
    # _gripper_from_angular(v) = (v + 0.5476 + 0.6213) / (1.4910 + 0.6213): a position p goes through both.
    angular = np.array([-1.0799, -0.1401, 0.9457])
    expected = (angular + 0.5476 + 0.6213) / (1.4910 + 0.6213)
    got = gripper_position_to_joint(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(got, expected, atol=2e-4)
    p = np.linspace(0.05, 1.0, 9)
    np.testing.assert_allclose(gripper_joint_to_position(gripper_position_to_joint(p)), p, atol=1e-9)
    actions = np.tile(np.linspace(-1, 1, 14), (3, 1))
    actions[:, [6, 13]] = 0.5
    out = ALOHA_REAL.actions_from_model(actions)
    np.testing.assert_array_equal(out[:, :6], actions[:, :6])  # joints: ALOHA's own convention, no flip
    np.testing.assert_allclose(out[:, [6, 13]], expected[1], atol=2e-4)


def test_a_real_aloha_client_is_served_by_a_simulator_policy_with_its_grippers_converted():
    policy = build_policy({"name": "scripted", "chunk": 10})
    reader = RequestReader(embodiment_of(policy), client=ALOHA_REAL, default_episode=EpisodeContext("transfer_cube", 3))
    assert reader.cameras == {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}
    server = PolicyServer(policy, reader, port=0, policy_name="scripted")
    frame = np.full((24, 32, 3), 90, np.uint8)
    with BackgroundServer(server) as url:
        client = WebsocketClientPolicy(url)
        assert client.get_server_metadata()["embodiment"] == "aloha_real"
        reply = client.infer({"images": {k: frame for k in reader.cameras}, "state": np.zeros(14), "prompt": "go"})
    from vidar.sim.experts import expert_joint_trajectory

    expert = expert_joint_trajectory("transfer_cube", 3)[:10]
    np.testing.assert_allclose(reply["actions"][:, :6], expert[:, :6], atol=1e-6)
    np.testing.assert_allclose(reply["actions"][:, 6], gripper_position_to_joint(expert[:, 6]), atol=1e-6)


# --- data of other robots --------------------------------------------------------------------------


def test_a_six_dim_robot_reads_with_its_own_cameras_prompt_and_black_third_view(so101):
    refs = open_episodes(so101)
    spec = refs[0].embodiment()
    assert spec.name == "lerobot:so101_follower" and spec.action_dim == 6 and spec.camera_names == ("front", "wrist")
    ep = refs[0].read()
    assert ep.action.shape == (30, 6) and ep.fps == 30 and ep.present == ("front", "wrist")
    frame = aggregate(ep.views, spec, 48, 32)
    (_, _, x0, x1), right = layout(spec, 48, 32)["wrist"], slice(16, 32)
    assert frame[:, 32:, right].max() == 0 and frame[:, 32:, x0:x1].max() > 0  # the third slot is black
    prompt = build_prompt(spec, ep.instruction, ep.present)
    assert "two views: a fixed front camera and a movable wrist camera" in prompt and "so101 follower robot" in prompt
    overridden = open_episodes(so101, robot="SO-101 arm", cameras={"front": {"role": "a fixed camera facing the arm"}})
    assert "facing the arm" in overridden[0].embodiment().cameras[0].role
    assert overridden[0].embodiment().robot == "SO-101 arm"


def test_openpi_style_keys_are_mapped_and_a_missing_mapping_is_a_clear_error(tmp_path):
    root = F.write_v3(tmp_path / "ds", [6], {"image": (24, 32), "wrist_image": (24, 32)}, fps=10, robot=OPENPI)
    refs = open_episodes(root, keys={"state": "state", "action": "actions"})
    ep = refs[0].read()
    assert ep.action.shape == (6, 34) and ep.qpos.shape == (6, 34) and refs[0].embodiment().camera_names == ("image", "wrist_image")
    np.testing.assert_allclose(ep.action[2], F.action_of(0, 2, 34))
    video_only = open_episodes(root)[0]  # no observation.state / action: only the video model can use it
    assert video_only.read().action is None and video_only.embodiment().action_dim == 0
    with pytest.raises(DataError, match="declares no `obs` feature.*state, actions, image"):
        open_episodes(root, keys={"state": "obs"})
    with pytest.raises(ConfigError, match="maps state and action"):
        open_episodes(root, keys={"joints": "state"})


def test_a_partial_download_serves_the_episodes_it_holds(tmp_path):
    root = F.write_v3(tmp_path / "partial", [30, 24, 30], SO101_CAMERAS, fps=30, robot=SO101, episodes_per_file=1)
    (root / "videos/observation.images.wrist/chunk-000/file-001.mp4").unlink()  # episode 1's video not downloaded
    with pytest.raises(DataError, match="episode 1 is missing.*data.episodes"):
        open_episodes(root)
    assert [r.entry.index for r in open_episodes(root, episodes=[0, 2])] == [0, 2]


def test_a_mapped_camera_that_does_not_exist_lists_the_datasets_cameras(so101):
    with pytest.raises(DataError, match=r"data.cameras.wrist names \['observation.images.wirst'\].*"
                                         r"observation.images.front, observation.images.wrist"):
        open_episodes(so101, cameras={"wrist": "observation.images.wirst"})[0].read()


def test_a_newer_minor_codebase_version_is_read_with_a_warning(tmp_path, caplog):
    root = F.write_v3(tmp_path / "ds", [6], SO101_CAMERAS, fps=30, robot=SO101, version="v3.1")
    with caplog.at_level(logging.WARNING):
        assert open_episodes(root)[0].read().action.shape == (6, 6)
    assert "v3.1 is newer than the v3.0" in caplog.text
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v4.0"}))
    with pytest.raises(DataError, match="v4.0"):
        open_episodes(root)


def test_a_video_only_source_feeds_clips_but_not_the_idm(tmp_path):
    views = {"top": np.full((12, 24, 32, 3), 70, np.uint8)}
    write_episode(tmp_path / "v" / "episode_0.hdf5", Episode(views, None, None, "wave", fps=10))
    refs = open_episodes(tmp_path / "v")
    item = ClipDataset(refs, 4, 5, 48, 32)[0]
    assert item["video"].shape == (4, 3, 48, 32) and "actions" not in item
    with pytest.raises(DataError, match="stores no actions.*video model only"):
        FrameDataset(refs, 48, 32)


def test_a_mixture_of_three_robots_batches_clips_without_their_signals(so101, g1, tmp_path):
    sim = _sim_episodes(tmp_path)
    dm = VideoDataModule([{"root": str(sim)}, {"root": str(so101)}, {"root": str(g1)}], num_frames=3, fps=10,
                         height=48, width=32, batch_size=6, val_episodes=0, samples_per_episode=2)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert batch["video"].shape == (6, 3, 3, 48, 32) and "actions" not in batch
    robots = {spec.name for d in dm.train_sets for spec in d.store.specs}
    assert robots == {"aloha", "lerobot:so101_follower", "lerobot:unitree_g1"}
    prompts = {d.store.load(0, np.array([0]))[3] for d in dm.train_sets}
    assert any("one view: a fixed high camera. The unitree g1 robot" in p for p in prompts)


def _sim_episodes(tmp_path):
    from vidar.sim.collect import collect_episodes

    out = tmp_path / "sim"
    collect_episodes("transfer_cube", out, episodes=1, seed=0, frame_stride=10, progress=False, height=24, width=32)
    return out


# --- training and serving for another robot ---------------------------------------------------------


def test_pretraining_mixes_simulator_episodes_with_a_humanoid_and_a_single_arm(compose_config, so101, g1, tmp_path):
    cfg = compose_config("target=video", "stage=[pretrain]")
    with open_dict(cfg):
        cfg.data.mixture = [{"root": str(_sim_episodes(tmp_path))}, {"root": str(so101)}, {"root": str(g1)}]
    summary = train(cfg, tmp_path / "run")
    assert summary["video"][0]["global_step"] == 2


def test_the_idm_trains_on_the_six_dim_robot_and_its_run_emits_six_dim_actions(compose_config, so101, tmp_path):
    run = tmp_path / "run"
    cfg = compose_config("target=idm", f"data.root={so101}", "data.height=48", "data.width=32")
    train(cfg, run)
    assert run_embodiment(run).name == "lerobot:so101_follower"
    assert OmegaConf.load(run / "config.yaml").idm.params.action_dim == 6
    model, _ = load_idm(run, "cpu")
    assert model.infer(torch.zeros(2, 3, 48, 32)).actions.shape == (2, 6)
    metrics = json.loads((run / "idm" / "metrics.json").read_text())
    assert list(metrics["l1_per_joint"]) == SO101.names


def test_the_embedded_default_trains_the_six_dim_robot_from_its_folder_alone(compose_config, tmp_path):
    # `python -m vidar train data.root=DIR` on the default's recipe (autoencoder, round-trip IDM, latent DiT), the
    # model sizes shrunk; episodes long enough for 8-frame clips at its 5 fps
    from conftest import tiny_recipe

    root = F.write_v3(tmp_path / "so101", [60, 60, 60], SO101_CAMERAS, fps=30, robot=SO101)
    tiny = tiny_recipe("data=", "data.generate", "callbacks=")
    cfg = compose_config(*tiny, "backbone.autoencoder.max_steps=2", f"data.root={root}", "idm_beside_video=false",
                         tiny=False, default=True)
    summary = train(cfg, tmp_path / "run")
    assert summary["autoencoder"]["global_step"] == summary["idm"]["global_step"] == 2
    assert [v["global_step"] for v in summary["video"]] == [2] and summary["evaluations"] == []  # no simulator
    assert OmegaConf.load(tmp_path / "run" / "config.yaml").idm.params.action_dim == 6


def test_a_run_of_another_robot_skips_simulator_work(compose_config):
    cfg = compose_config("data=sim", "callbacks=sim_eval", tiny=False)
    spec = from_lerobot_info({"robot_type": "so101_follower", "fps": 30, "features": F._features(
        SO101_CAMERAS, 30, False, "info", False, "libsvtav1", SO101)})
    for_embodiment(cfg, spec)
    assert cfg.callbacks.aloha_eval is None and cfg.data.idm_eval is None and list(cfg.data.mixture) == []
    assert list(cfg.stage) == ["finetune"] and cfg.idm.params.action_dim == 6
    aloha = compose_config("data=sim", "callbacks=sim_eval", tiny=False)
    for_embodiment(aloha, ALOHA)
    assert aloha.callbacks.aloha_eval is not None and len(aloha.data.mixture) == 2
    with pytest.raises(ConfigError, match="action_dim=14 but the target embodiment"):
        for_embodiment(compose_config("idm.params.action_dim=14"), spec)


@pytest.fixture(scope="module")
def so101_run(so101, tmp_path_factory, cache_dir):
    import os
    import subprocess
    import sys

    from conftest import TINY, bare

    run = tmp_path_factory.mktemp("so101_run")
    env = {**os.environ, "VIDAR_CACHE": str(cache_dir), "HYDRA_FULL_ERROR": "0"}
    result = subprocess.run([sys.executable, "-m", "vidar", "train", *bare([*TINY, f"data.root={so101}", "stage=[finetune]",
                             f"hydra.run.dir={run}"])], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return run


def test_a_six_dim_run_is_served_and_an_openpi_client_gets_six_dim_actions(so101_run):
    policy = build_policy({"name": "vidar", "run": str(so101_run), "candidates": 1, "steps": 2, "device": "cpu"})
    spec = embodiment_of(policy)
    assert spec.action_dim == 6 and spec.control_hz == 30
    reader = RequestReader(spec)
    frame = np.full((24, 32, 3), 80, np.uint8)
    with BackgroundServer(PolicyServer(policy, reader, port=0, policy_name="vidar")) as url:
        client = WebsocketClientPolicy(url)
        metadata = client.get_server_metadata()
        reply = client.infer({"images": {"front": frame, "wrist": frame}, "state": np.zeros(6), "prompt": "pick"})
        with pytest.raises(RuntimeError, match=r"`state` must have shape \[6\]"):
            client.infer({"images": {"front": frame, "wrist": frame}, "state": np.zeros(14), "prompt": "pick"})
    assert metadata["action_dim"] == 6 and metadata["state_dim"] == 6 and metadata["cameras"] == ["front", "wrist"]
    assert reply["actions"].ndim == 2 and reply["actions"].shape[1] == 6 and np.isfinite(reply["actions"]).all()
    with pytest.raises(ConfigError, match="converts to and from 'aloha'.*policy acts for 'lerobot:so101_follower'"):
        RequestReader(spec, client=ALOHA_REAL)
    with pytest.raises(ConfigError, match="sends 14 state entries but the policy's embodiment .* has 6"):
        RequestReader(spec, client=ALOHA)
    with pytest.raises(ConfigError, match="takes 14 actions but policy vidar emits 6"):
        PolicyServer(policy, RequestReader(ALOHA), port=0, policy_name="vidar")


def test_evaluating_another_robot_in_the_aloha_simulator_is_refused(so101_run):
    from vidar.sim.evaluate import evaluate_policy

    policy = build_policy({"name": "vidar", "run": str(so101_run), "candidates": 1, "steps": 2, "device": "cpu"})
    with pytest.raises(ConfigError, match="lerobot:so101_follower.*6 actions.*ALOHA simulator does not run"):
        evaluate_policy(policy, "transfer_cube", "clean", episodes=1)


def test_a_state_of_another_size_is_a_bad_request():
    reader = RequestReader(ALOHA)
    with pytest.raises(BadRequest, match=r"shape \[14\]"):
        reader.state(np.zeros(6))


# --- convert keeps the data ---------------------------------------------------------------------


def test_convert_round_trip_keeps_robot_type_names_indices_and_invents_nothing(so101, tmp_path):
    h5 = tmp_path / "h5"
    convert(so101, h5)
    files = sorted(p.name for p in h5.glob("*.hdf5"))
    assert files == ["episode_0.hdf5", "episode_1.hdf5", "episode_2.hdf5"]
    with h5py.File(h5 / "episode_1.hdf5") as f:
        assert not f.attrs["sim"] and f.attrs["embodiment"] == "lerobot:so101_follower"
        assert json.loads(f.attrs["embodiment_spec"])["action_names"] == SO101.names
    back = tmp_path / "back"
    convert(h5, back)
    info = json.loads((back / "meta/info.json").read_text())
    assert info["robot_type"] == "so101_follower" and info["fps"] == 30
    assert info["features"]["action"]["names"] == SO101.names and info["features"]["action"]["shape"] == [6]
    assert "observation.velocity" not in info["features"]  # the source recorded none
    sources = json.loads((back / SOURCE_EPISODES).read_text())["episodes"]
    assert [s["source"].rsplit("/", 1)[-1] for s in sources] == files
    again = open_episodes(back)[1].read()
    np.testing.assert_allclose(again.action, np.stack([F.action_of(1, t, 6) for t in range(24)]), atol=1e-6)
