"""`python -m vidar train`: stages, targets, resume, and clear errors on bad input."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vidar.commands.train import train
from vidar.errors import ConfigError, DataError, TrainingError


def test_stages_run_in_order_and_each_starts_from_the_previous_weights(compose_config, tmp_path):
    # with lr 0 the fine-tuning stage cannot move: its weights must be the pre-training ones exactly
    cfg = compose_config("target=video", "stage.finetune.lr=0.0")
    summary = train(cfg, tmp_path)
    assert [s["name"] for s in summary["video"]] == ["pretrain", "finetune"]
    pretrain = load_file(tmp_path / "video/pretrain/weights.safetensors")
    finetune = load_file(tmp_path / "video/finetune/weights.safetensors")
    assert pretrain.keys() == finetune.keys()
    for key in pretrain:
        torch.testing.assert_close(finetune[key], pretrain[key])
    # and pre-training did train: its final layer left its zero init
    assert pretrain["backbone.final.weight"].abs().sum() > 0
    assert (tmp_path / "video/finetune/samples").is_dir()


def test_a_finished_run_is_skipped_when_run_again(compose_config, tmp_path):
    cfg = compose_config("target=video", "stage=[finetune]")
    train(cfg, tmp_path)
    weights = tmp_path / "video/finetune/weights.safetensors"
    stamp = weights.stat().st_mtime_ns
    summary = train(cfg, tmp_path)
    assert summary["video"][0]["skipped"] and weights.stat().st_mtime_ns == stamp


def finetune_for(compose_config, folder):
    """Train target=video's finetune stage in `folder` for a given number of steps, checkpointing every step."""
    return lambda steps: train(compose_config("target=video", "stage=[finetune]",
                                              "callbacks.checkpoint.every_n_train_steps=1",
                                              f"trainer.max_steps={steps}"), folder)


def test_a_finished_stage_rerun_with_other_max_steps_is_refused_and_trains_on_once_its_weights_are_moved(
        compose_config, tmp_path):
    run = finetune_for(compose_config, tmp_path)
    run(2)
    folder = tmp_path / "video/finetune"
    weights = folder / "weights.safetensors"
    stamp = weights.stat().st_mtime_ns
    for steps in (1, 4):  # fewer or more steps than the weights were trained for: neither is skipped silently
        with pytest.raises(ConfigError, match=f"finished under max_steps 2 .* max_steps is now {steps}: set the "
                                              "stage's max_steps back to 2 .* move weights.safetensors out of"):
            run(steps)
    assert weights.stat().st_mtime_ns == stamp  # nothing written
    weights.rename(tmp_path / "two_steps.safetensors")  # the error's way on: train the stage on to 4 steps
    run(4)
    stage = json.loads((folder / "stage.json").read_text())
    assert (stage["resumed_from_step"], stage["global_step"], stage["max_steps"]) == (2, 4, 4)
    assert load_file(weights).keys() == load_file(tmp_path / "two_steps.safetensors").keys()
    assert run(4)["video"][0]["skipped"]


def test_a_stage_with_a_time_budget_stops_at_it_and_says_so(compose_config, tmp_path, caplog):
    budget = ["target=video", "stage=[finetune]", "trainer.max_steps=-1", "stage.finetune.max_steps=500"]
    cfg = compose_config(*budget, "stage.finetune.max_minutes=0.01")  # 0.6 s: a few steps of the tiny model
    with caplog.at_level("INFO", logger="vidar.stages"):
        summary = train(cfg, tmp_path)
    stage = json.loads((tmp_path / "video/finetune/stage.json").read_text())
    assert f"time budget (max_minutes 0.01) ended it at step {stage['global_step']} of max_steps 500" in caplog.text
    assert 0 < summary["video"][0]["global_step"] == stage["global_step"] < 500
    assert stage["stopped_by_time"] and stage["max_minutes"] == pytest.approx(0.01)
    assert 0.01 <= stage["train_minutes"] < 1.0
    assert (tmp_path / "video/finetune/weights.safetensors").exists()
    # a finished stage rerun under another budget is refused, not skipped
    with pytest.raises(ConfigError, match="finished under max_minutes 0.01 .* max_minutes is now 0.5: set it back"):
        train(compose_config(*budget, "stage.finetune.max_minutes=0.5"), tmp_path)
    assert train(cfg, tmp_path)["video"][0]["skipped"]
    with pytest.raises(ConfigError, match="finished under max_minutes 0.01 .* max_minutes is now null: set it back to "
                                          "0.01"):
        train(compose_config(*budget), tmp_path)


def test_a_resumed_stage_counts_the_minutes_its_checkpoint_holds(compose_config, tmp_path):
    def run(steps):
        train(compose_config("target=video", "stage=[finetune]", "callbacks.checkpoint.every_n_train_steps=1",
                             "trainer.max_steps=-1", f"stage.finetune.max_steps={steps}",
                             "stage.finetune.max_minutes=30"), tmp_path)
        return json.loads((tmp_path / "video/finetune/stage.json").read_text())

    first = run(2)
    assert not first["stopped_by_time"] and first["global_step"] == 2 and first["train_minutes"] > 0
    folder = tmp_path / "video/finetune"
    (folder / "weights.safetensors").unlink()  # train on to step 4 from the step-2 checkpoint
    last = folder / "checkpoints/last.ckpt"
    checkpoint = torch.load(last, weights_only=False)
    timer = next(key for key in checkpoint["callbacks"] if "Timer" in key)
    checkpoint["callbacks"][timer]["time_elapsed"]["train"] = 31 * 60.0  # as if it had trained 31 minutes
    torch.save(checkpoint, last)
    resumed = run(4)  # its 30 minutes are spent already: it ends where the checkpoint is
    assert (resumed["resumed_from_step"], resumed["global_step"]) == (2, 2)
    assert resumed["stopped_by_time"] and resumed["train_minutes"] >= 31


def test_a_trainer_max_time_set_by_hand_is_no_stage_budget_and_a_rerun_is_skipped(compose_config, tmp_path):
    cfg = compose_config("target=all", "stage=[finetune]", "+trainer.max_time=00:01:00:00")  # every stage's
    train(cfg, tmp_path)
    for folder in ("idm", "video/finetune"):
        assert "max_minutes" not in json.loads((tmp_path / folder / "stage.json").read_text())
    summary = train(cfg, tmp_path)
    assert summary["idm"]["skipped"] and summary["video"][0]["skipped"]


@pytest.mark.parametrize("overrides, message", [
    (["stage.finetune.max_minutes=0"], "stage.finetune.max_minutes must be a positive number of minutes or null"),
    (["stage.finetune.max_minutes=soon"], "stage.finetune.max_minutes must be a float or null"),
    (["stage.finetune.max_minutes=5", "+trainer.max_time=00:00:10:00"], "trainer.max_time=.* and a stage's "
                                                                       "max_minutes=5.0 both set a time budget"),
])
def test_a_bad_time_budget_is_refused_by_name(compose_config, tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        train(compose_config("target=video", "stage=[finetune]", *overrides), tmp_path)
    assert not (tmp_path / "video/finetune/weights.safetensors").exists()


def test_an_interrupted_stage_whose_checkpoint_is_past_max_steps_is_refused(compose_config, tmp_path):
    run = finetune_for(compose_config, tmp_path)
    run(3)
    (tmp_path / "video/finetune/weights.safetensors").unlink()  # as if it had been killed after its last checkpoint
    with pytest.raises(ConfigError, match="checkpoint .*last.ckpt is at step 3, past its max_steps 2: set the "
                                          "stage's max_steps to 3 or more"):
        run(2)
    assert run(3)["video"][0]["resumed_from_step"] == 3  # the step it is at finishes it, as configured


def test_target_all_trains_idm_then_video_and_writes_validation_videos(compose_config, tmp_path):
    summary = train(compose_config("stage=[finetune]"), tmp_path)
    assert summary["idm"]["global_step"] == 2
    samples = sorted((tmp_path / "video/finetune/samples").iterdir())
    assert {p.suffix for p in samples} == {".mp4", ".png", ".json"}  # videos, strips, the imagined frames' error
    metrics = (tmp_path / "video/finetune/version_0/metrics.csv").read_text()
    assert "train/loss" in metrics


def test_target_all_ends_with_the_full_policy_evaluated_in_the_sim_with_the_run_s_idm(compose_config, tmp_path,
                                                                                      capsys):
    small = ["callbacks=sim_eval", "callbacks.aloha_eval.episodes=1", "callbacks.aloha_eval.max_steps=20",
             "callbacks.aloha_eval.camera_height=24", "callbacks.aloha_eval.camera_width=32",
             "callbacks.aloha_eval.policy_factory.policy.candidates=2", "callbacks.aloha_eval.policy_factory.policy.steps=1"]
    summary = train(compose_config("stage=[finetune]", *small), tmp_path)
    assert [e["stage"] for e in summary["evaluations"]] == ["idm", "finetune"]
    assert [e["policy"] for e in summary["evaluations"]] == ["ReplayPolicy", "VidarPolicy"]
    results = json.loads(next((tmp_path / "video/finetune/eval").glob("step_*/results.json")).read_text())
    chunks = results["per_episode"][0]["policy"]["chunks"]
    assert chunks and len(chunks[0]["scores"]) == 2  # K = 2 candidates ranked by the default heuristic
    assert "VidarPolicy on transfer_cube/clean: success rate" in capsys.readouterr().out


def test_nan_loss_stops_training_with_a_clear_error(compose_config, tmp_path):
    cfg = compose_config("target=video", "stage=[finetune]", "stage.finetune.lr=1e20", "trainer.gradient_clip_val=null",
                         "stage.finetune.warmup_steps=0", "trainer.max_steps=4")
    with pytest.raises(TrainingError, match="loss is (nan|inf).*Lower the learning rate"):
        train(cfg, tmp_path)


def test_missing_data_folder_says_how_to_make_one(compose_config, tmp_path):
    cfg = compose_config("target=video", "stage=[finetune]", f"data.root={tmp_path}/nothing", "data.generate=null")
    with pytest.raises(DataError, match=r"does not exist.*vidar collect"):
        train(cfg, tmp_path / "run")


def test_empty_data_folder_is_an_error(compose_config, tmp_path):
    (tmp_path / "empty").mkdir()
    cfg = compose_config("target=idm", f"data.root={tmp_path}/empty", "data.generate=null")
    with pytest.raises(DataError, match="no .*hdf5|empty"):
        train(cfg, tmp_path / "run")


def test_unknown_data_generator_is_a_config_error(compose_config, tmp_path):
    cfg = compose_config("target=idm", f"data.root={tmp_path}/x", "data.generate.kind=blender")
    with pytest.raises(ConfigError, match="generate.kind='blender'"):
        train(cfg, tmp_path / "run")


def test_bad_target_and_empty_mixture_are_config_errors(compose_config, tmp_path):
    with pytest.raises(ConfigError, match="target='both'"):
        train(compose_config("target=both"), tmp_path)
    with pytest.raises(ConfigError, match="data.mixture, which is empty"):
        train(compose_config("target=video", "data.mixture=[]"), tmp_path)


def test_unknown_plugin_on_the_command_line_is_one_line_and_exit_2(run_cli):
    result = run_cli("train", "backbone=nope")
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "Traceback" not in result.stderr
    assert "unknown backbone 'nope'; available: hunyuan, latent_dit, tiny_dit, wan22" in result.stderr


def test_usage_and_command_help(run_cli):
    usage = run_cli()
    assert usage.returncode == 0 and "train" in usage.stdout and "collect" in usage.stdout
    help_text = run_cli("train", "--help")
    assert help_text.returncode == 0
    for group in ("backbone", "idm", "reranker", "stage", "data", "trainer", "callbacks", "logger"):
        assert f"{group}:" in help_text.stdout
    assert run_cli("fly").returncode == 2


def test_list_shows_every_builtin_and_its_state(run_cli):
    result = run_cli("list")
    assert result.returncode == 0
    lines = {line.split()[1]: line for line in result.stdout.splitlines()[1:]}
    assert set(lines) >= {"tiny_dit", "wan22", "hunyuan", "resnet", "midm", "clip", "vlm", "heuristic", "action",
                          "none", "scripted", "replay", "vidar"}
    assert all("available" in lines[name] for name in ("clip", "tiny_dit", "hunyuan", "vidar"))


def cli_tiny(*extra: str) -> list[str]:
    from conftest import TINY, bare

    return bare([*TINY, *extra])


def test_two_value_multirun_produces_two_runs(run_cli, tmp_path):
    result = run_cli("train", "-m", *cli_tiny("target=video", "stage=[finetune]", "video.timestep_shift=1.0,3.0",
                                               f"hydra.sweep.dir={tmp_path}"))
    assert result.returncode == 0, result.stderr[-2000:]
    runs = sorted(p for p in tmp_path.iterdir() if p.is_dir() and p.name.isdigit())
    assert [p.name for p in runs] == ["0", "1"]
    shifts = [json.loads((p / "video/finetune/stage.json").read_text()) and
              (p / "config.yaml").read_text() for p in runs]
    assert "timestep_shift: 1.0" in shifts[0] and "timestep_shift: 3.0" in shifts[1]
    assert not (tmp_path / "idm_summary.md").exists()  # the IDM summary callback only acts on IDM runs


def checkpoint_step(path) -> int:
    """The global step stored in a Lightning checkpoint."""
    return int(torch.load(path, map_location="cpu", weights_only=True).get("global_step", 0))


def test_killed_training_resumes_from_its_checkpoint_at_the_same_step(cache_dir, tmp_path):
    import os

    args = [sys.executable, "-m", "vidar", "train", *cli_tiny(
        "target=video", "stage=[finetune]", "trainer.max_steps=400", "callbacks.checkpoint.every_n_train_steps=3",
        "trainer.val_check_interval=1000", f"hydra.run.dir={tmp_path}")]
    env = {**os.environ, "VIDAR_CACHE": str(cache_dir)}
    last = tmp_path / "video/finetune/checkpoints/last.ckpt"
    process = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not (last.exists() and checkpoint_step(last) >= 6):
            time.sleep(0.5)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    saved = checkpoint_step(last)
    assert saved >= 6 and not (tmp_path / "video/finetune/weights.safetensors").exists()

    resumed = subprocess.run([*args[:-1], "trainer.max_steps=" + str(saved + 3), args[-1]], env=env,
                             capture_output=True, text=True, timeout=240)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    stage = json.loads((tmp_path / "video/finetune/stage.json").read_text())
    assert stage["resumed_from_step"] == saved and stage["global_step"] == saved + 3


def test_a_run_folder_moved_before_resuming_keeps_one_last_checkpoint_the_newest(compose_config, tmp_path):
    """Lightning versions a last.ckpt it did not write itself (last-v1.ckpt) unless told not to; vidar resumes
    from last.ckpt, so a moved run would resume twice from the step it had when it was moved."""
    import shutil

    def interrupted_at(steps: int, folder) -> None:
        train(compose_config("target=video", "stage=[finetune]", "callbacks.checkpoint.every_n_train_steps=1",
                             f"trainer.max_steps={steps}"), folder)
        (folder / "video/finetune/weights.safetensors").unlink()  # as if the stage had been interrupted

    interrupted_at(2, tmp_path / "here")
    shutil.move(tmp_path / "here", tmp_path / "moved")
    interrupted_at(4, tmp_path / "moved")
    checkpoints = tmp_path / "moved/video/finetune/checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["last.ckpt"]
    assert checkpoint_step(checkpoints / "last.ckpt") == 4
    interrupted_at(6, tmp_path / "moved")
    assert json.loads((tmp_path / "moved/video/finetune/stage.json").read_text())["resumed_from_step"] == 4


def test_tensorboard_logger_is_one_override_away(compose_config, tmp_path):
    train(compose_config("target=video", "stage=[finetune]", "logger=tensorboard"), tmp_path)
    assert list((tmp_path / "video/finetune").rglob("events.out.tfevents.*"))


def test_weights_of_another_model_are_refused_not_partially_loaded(tmp_path):
    from vidar.backbones.tiny_dit import TinyDiT
    from vidar.checkpoints import load_weights, save_weights

    small = TinyDiT(dim=32, depth=1, heads=2, text_dim=16, text_layers=1)
    path = save_weights(small, tmp_path / "w.safetensors", {"name": "tiny_dit", "params": "small"})
    other = TinyDiT(dim=64, depth=1, heads=2, text_dim=16, text_layers=1)
    before = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(ConfigError, match="holds weights of"):
        load_weights(other, path, {"name": "conv3d", "params": "{}"})
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())
    load_weights(TinyDiT(dim=32, depth=1, heads=2, text_dim=16, text_layers=1), path,
                 {"name": "tiny_dit", "params": "small"})


def test_resuming_a_checkpoint_of_another_backbone_is_a_clear_error(compose_config, tmp_path):
    from conftest import TINY_DATA

    train(compose_config("target=video", "stage=[finetune]", "callbacks.checkpoint.every_n_train_steps=1"), tmp_path)
    (tmp_path / "video/finetune/weights.safetensors").unlink()  # as if the stage had been interrupted
    other = compose_config(*TINY_DATA, "target=video", "stage=[finetune]", "backbone=wan22",
                           "backbone.preset=tiny", "data.num_frames=5", "data.height=96", tiny=False)
    with pytest.raises(ConfigError, match="is a checkpoint of .*tiny_dit.*start a new run folder"):
        train(other, tmp_path)
    assert (tmp_path / "video/finetune/checkpoints/last.ckpt").is_file()  # nothing was overwritten


def test_weights_from_a_gathered_state_dict_store_tied_weights_once_and_reload(tmp_path):
    from safetensors import safe_open

    from vidar.backbones.wan22 import Wan22Backbone
    from vidar.checkpoints import load_weights, save_weights, tied_copies

    torch.manual_seed(0)
    model = Wan22Backbone(preset="tiny")
    tied = tied_copies(model)
    assert tied == {"text_encoder.encoder.embed_tokens.weight"}  # UMT5 ties it to text_encoder.shared
    ident = {"name": "wan22", "params": "tiny"}
    path = save_weights(model, tmp_path / "w.safetensors", ident, state=model.state_dict())  # as FSDP gathers it
    with safe_open(str(path), framework="pt") as f:
        assert tied.isdisjoint(f.keys()) and "text_encoder.shared.weight" in f.keys()
    torch.manual_seed(1)
    other = Wan22Backbone(preset="tiny")
    load_weights(other, path, ident)
    for (name, a), b in zip(model.state_dict().items(), other.state_dict().values()):
        assert torch.equal(a, b), name
    assert other.text_encoder.encoder.embed_tokens.weight is other.text_encoder.shared.weight


def test_the_idm_table4_experiment_stops_at_the_accuracy_threshold(compose_config, tmp_path):
    # the named experiment with its data swapped for tiny synthetic episodes: it must end at the first
    # validation once idm/train_accuracy passes the threshold (-1 here), and run on without one (1.01)
    from vidar.data.synthetic import ensure_synthetic_dataset

    ensure_synthetic_dataset(tmp_path / "data", episodes=3, num_steps=40)
    small = [f"data.root={tmp_path / 'data'}", "data.generate=null",
             "data.idm_eval=null", "data.val_episodes=1", "idm.train.max_steps=12", "idm.optim.warmup_steps=2",
             "trainer.max_steps=-1",
             "trainer.val_check_interval=4", "idm.train.val_train_episodes=1", "callbacks.checkpoint.every_n_train_steps=4"]
    stopped = train(compose_config("experiment=idm_table4", *small, "callbacks.reached_95_percent.stopping_threshold=-1"),
                    tmp_path / "stopped")
    assert stopped["idm"]["global_step"] == 4
    metrics = next((tmp_path / "stopped/idm").rglob("metrics.csv")).read_text().splitlines()[0]
    assert "idm/train_accuracy" in metrics
    full = train(compose_config("experiment=idm_table4", *small, "callbacks.reached_95_percent.stopping_threshold=1.01"),
                 tmp_path / "full")
    assert full["idm"]["global_step"] == 12


def test_the_fewshot_experiment_fine_tunes_on_the_selected_episodes_with_and_without_pre_training(
        compose_config, tmp_path):
    from conftest import TINY
    from vidar.stages.video import stage_sources, video_datamodule
    from vidar.training.settings import TrainSettings
    from vidar.data.synthetic import ensure_synthetic_dataset

    ensure_synthetic_dataset(tmp_path / "target", episodes=6, num_steps=40)
    ensure_synthetic_dataset(tmp_path / "other", episodes=2, num_steps=40, seed=7, style=1)
    small = [f"data.root={tmp_path / 'target'}", "data.generate=null", "data.episodes=[0,1,4,5]", "data.val_episodes=2",
             f"data.mixture=[{{root:'{tmp_path / 'other'}'}}]", "callbacks.aloha_eval=null", "video.val_samples=1",
             "trainer.val_check_interval=2", "stage.finetune.max_steps=2",
             "trainer.max_steps=-1"]
    tiny = [o for o in TINY if not o.startswith("data.mixture")]  # the experiment brings its own mixture
    cfg = compose_config(*tiny, "experiment=fewshot", *small, tiny=False)
    run = TrainSettings.from_config(cfg)
    datamodule = video_datamodule(stage_sources(run, run.stages[-1]), run)
    datamodule.setup("fit")
    labels = [e.label for e in datamodule.train_sets[0].store.episodes + datamodule.val_set.store.episodes]
    assert [Path(label).name for label in labels] == ["episode_0000.hdf5", "episode_0001.hdf5",
                                                      "episode_0004.hdf5", "episode_0005.hdf5"]  # N = 2, 2 held out
    pretrained = train(compose_config(*tiny, "experiment=fewshot", *small, "stage.pretrain.max_steps=2", tiny=False),
                       tmp_path / "pretrained")
    assert [s["name"] for s in pretrained["video"]] == ["pretrain", "finetune"]
    none = train(compose_config(*tiny, "experiment=fewshot", *small, "stage=[finetune]", tiny=False), tmp_path / "none")
    assert [s["name"] for s in none["video"]] == ["finetune"] and none["video"][0]["global_step"] == 2
    logged = next((tmp_path / "none/video/finetune").rglob("metrics.csv")).read_text().splitlines()[0]
    assert "val/imagined_psnr" in logged and "val/loss" in logged


def test_a_run_whose_video_stage_cannot_load_stops_before_any_stage_trains(compose_config, tmp_path):
    from conftest import TINY_DATA

    cfg = compose_config(*TINY_DATA, "backbone=wan22", tiny=False)
    with pytest.raises(ConfigError, match="backbone=wan22 preset=ti2v_5b needs weights"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "idm").exists()  # nothing trained, nothing collected
    missing = tmp_path / "no_weights"
    cfg = compose_config(*TINY_DATA, "backbone=wan22", f"backbone.pretrained={missing}", tiny=False)
    with pytest.raises(ConfigError, match=f"weights folder {missing} does not exist"):
        train(cfg, tmp_path / "run")
    (missing / "vae").mkdir(parents=True)
    with pytest.raises(ConfigError, match="lacks transformer/, text_encoder/, tokenizer/"):
        train(cfg, tmp_path / "run")


def test_a_run_that_renders_without_a_working_gl_stops_before_any_stage_trains(tmp_path):
    """MuJoCo refuses a bad MUJOCO_GL on import: the run stops in seconds, naming the fix, before the IDM trains."""
    import os
    import subprocess
    import sys

    from conftest import TINY, bare

    env = {**os.environ, "MUJOCO_GL": "nonsense", "HYDRA_FULL_ERROR": "0"}
    result = subprocess.run([sys.executable, "-m", "vidar", "train", *bare([*TINY, "callbacks=sim_eval"]),
                             f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "renders in the MuJoCo simulator" in result.stderr and "MUJOCO_GL" in result.stderr
    assert not (tmp_path / "idm").exists()
