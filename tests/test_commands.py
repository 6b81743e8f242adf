"""generate, the config-to-maths path, EMA, the reranker, and the README / CI / wheel contracts."""

import json
import os
import re
import subprocess
import sys
import zipfile

import pytest
import torch

from conftest import ROOT
from vidar.backbones.tiny_dit import TinyDiT
from vidar.commands.generate import generate
from vidar.commands.train import train
from vidar.runs import video_module
from vidar.training.settings import TrainSettings
from vidar.errors import ConfigError
from vidar.video import flow


def test_generate_writes_k_videos_from_a_trained_run(compose_config, tmp_path):
    train(compose_config("target=video", "stage=[finetune]"), tmp_path / "run")
    cfg = compose_config(f"run={tmp_path / 'run'}", "samples=2", "steps=2", command="generate")
    summary = generate(cfg, tmp_path / "gen")
    assert summary["seeds"] == [0, 1] and len(summary["videos"]) == 2
    assert all((tmp_path / "gen" / f"sample_seed{s}.mp4").stat().st_size > 0 for s in (0, 1))
    assert "The aloha robot is currently performing the following task" in summary["prompt"]


def test_generate_without_a_finished_run_says_what_is_missing(compose_config, tmp_path):
    with pytest.raises(ConfigError, match="no config.yaml"):
        generate(compose_config(f"run={tmp_path}", command="generate"), tmp_path / "gen")


def test_timestep_config_values_reach_the_sampled_times(compose_config, monkeypatch):
    cfg = compose_config("video.timestep_sampler=uniform", "video.timestep_shift=7.0")
    run = TrainSettings.from_config(cfg)
    module = video_module(run.video, run.stages[-1].optim(run.backbone_optim), run.clips.fps,
                          TinyDiT(dim=32, depth=1, heads=2, text_dim=16, text_layers=1, patch_size=(1, 4, 4)))
    seen = {}
    original = flow.sample_timesteps

    def spy(n, kind, shift, *args, **kwargs):
        seen.update(kind=kind, shift=shift)
        return original(n, kind, shift, *args, **kwargs)

    monkeypatch.setattr(flow, "sample_timesteps", spy)
    module.flow_loss(torch.zeros(2, 4, 3, 48, 32), ["a", "b"])
    assert seen == {"kind": "uniform", "shift": 7.0}
    assert module.hparams.lr == cfg.backbone.optim.lr


def test_ema_decay_trains_with_an_averaged_copy(compose_config, tmp_path):
    cfg = compose_config("target=video", "stage=[finetune]", "video.ema_decay=0.5", "trainer.max_steps=3")
    summary = train(cfg, tmp_path)
    assert summary["video"][0]["global_step"] == 3
    checkpoint = torch.load(tmp_path / "video/finetune/checkpoints/last.ckpt", weights_only=True)
    assert any("EMAWeightAveraging" in key for key in checkpoint.get("callbacks", {}))


@pytest.mark.parametrize("average_first", [True, False])
def test_the_evaluation_judges_the_averaged_weights_the_stage_exports(average_first):
    import lightning as L
    from lightning.pytorch.callbacks import EMAWeightAveraging

    from vidar.callbacks import AlohaEvalCallback

    class Line(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.layer = torch.nn.Linear(1, 1)

        def training_step(self, batch, _):
            return ((self.layer(batch[0]) - 3.0) ** 2).mean()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.2)

    seen, raw = {}, {}

    def recorder(module):  # a policy factory that notes the weights it would judge and judges none
        seen[module.trainer.global_step] = module.layer.bias.item()

    class Raw(L.Callback):  # the module's own weights after each step's evaluation
        def on_train_batch_end(self, trainer, pl_module, *_):
            raw[trainer.global_step] = pl_module.layer.bias.item()

    ema = EMAWeightAveraging(decay=0.5)
    # build_callbacks puts the average first; a user's own list may not, and the closing evaluation holds either way
    evaluation = AlohaEvalCallback(recorder, every_n_steps=2 if average_first else None)
    callbacks = [ema, evaluation, Raw()] if average_first else [evaluation, ema, Raw()]
    module = Line()
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.ones(8, 1)), batch_size=1)
    L.Trainer(max_steps=5, logger=False, enable_checkpointing=False, enable_progress_bar=False,
              callbacks=callbacks).fit(module, data)
    assert set(seen) == ({2, 4, 5} if average_first else {5})
    if average_first:  # mid-training: the average, not the weights being trained
        assert seen[2] != pytest.approx(raw[2]) and seen[4] != pytest.approx(raw[4])
    assert seen[5] == pytest.approx(module.layer.bias.item())  # at the end: what the stage exports, the average
    assert module.layer.bias.item() != pytest.approx(raw[5])


def test_cosine_and_cooldown_stages_end_at_a_zero_learning_rate_and_a_constant_one_at_its_rate(compose_config,
                                                                                                 tmp_path):
    rates = {}
    for decay in ("constant", "cosine", "cooldown"):
        cfg = compose_config("target=video", "stage=[finetune]", "trainer.max_steps=4", "stage.finetune.warmup_steps=1",
                             f"stage.finetune.lr_decay={decay}", "callbacks.checkpoint.every_n_train_steps=1")
        train(cfg, tmp_path / decay)
        checkpoint = torch.load(tmp_path / decay / "video/finetune/checkpoints/last.ckpt", weights_only=True)
        rates[decay] = checkpoint["lr_schedulers"][0]["_last_lr"][0]
        lr = cfg.backbone.optim.lr
    zero = pytest.approx(0.0, abs=1e-12)
    assert rates == {"constant": pytest.approx(lr), "cosine": zero, "cooldown": zero}
    with pytest.raises(ConfigError, match=r"stage.finetune.lr_decay must be one of constant, cosine, cooldown, got "):
        TrainSettings.from_config(compose_config("stage.finetune.lr_decay=linear"))
    with pytest.raises(ConfigError, match=r"stage.finetune.lr_cooldown is the fraction .* in \(0, 1\]; got 1.5"):
        TrainSettings.from_config(compose_config("stage.finetune.lr_cooldown=1.5"))


def readme_commands() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    quick_start = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", quick_start)


def test_readme_quick_start_has_two_commands_and_ci_runs_the_test_one_verbatim():
    commands = readme_commands()
    assert commands == ["pip install -e . -c constraints.txt && python -m vidar train",
                        'pip install -e ".[test]" -c constraints.txt && pip install --no-deps "openpi-client==0.1.2" '
                        "&& python -m pytest"]
    assert commands[1] in (ROOT / ".ci" / "run").read_text().splitlines()


def test_the_package_declares_ranges_and_the_tested_pins_live_in_the_constraints_file():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_deps = [d for d in dependencies if re.match(r"torch(vision)?\b", d)]
    assert len(torch_deps) == 2 and not any("==" in d for d in torch_deps), torch_deps  # users bring their own build
    pins = dict(line.split("==") for line in (ROOT / "constraints.txt").read_text().splitlines()
                if line and not line.startswith("#"))
    assert pins["torch"] == "2.14.1" and pins["torchvision"] == "0.29.1"
    from importlib.metadata import version

    assert version("torch").split("+")[0] == pins["torch"]  # the suite runs with the pinned versions


def test_the_wheel_ships_the_configs_and_the_hydra_plugin(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("vidar-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("vidar/conf/train.yaml", "vidar/conf/backbone/tiny_dit.yaml", "vidar/conf/stage/finetune.yaml",
                     "hydra_plugins/vidar_searchpath/__init__.py", "vidar/cli.py"):
        assert required in names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "[vidar.backbones]" in text and "tiny_dit = vidar.backbones.tiny_dit:TinyDiT" in text

    # installed from the wheel (not editable), vidar composes its configs from inside the package
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run([sys.executable, "-c", "from vidar.paths import config_dir; print(config_dir())"],
                           capture_output=True, text=True, env=env, cwd=tmp_path, check=True).stdout.strip()
    assert where == str(site / "vidar" / "conf")
    shown = subprocess.run([sys.executable, "-m", "vidar", "train", "--help"], capture_output=True, text=True,
                           env=env, cwd=tmp_path, timeout=120)
    assert shown.returncode == 0 and "tiny_dit" in shown.stdout


def test_the_embedded_default_is_the_recipe_at_30_minutes_and_runs_every_stage(compose_config, tmp_path, capsys):
    from conftest import tiny_recipe

    from vidar.data.synthetic import ensure_synthetic_dataset

    default = compose_config(tiny=False, default=True)  # `python -m vidar train`, no arguments
    recipe = compose_config("experiment=cpu_policy", tiny=False)
    assert default.target == "all" and default.idm_beside_video and list(default.stage) == ["finetune"]
    assert default.data.generate.kind == "sim" and default.data.root == recipe.data.root  # the recipe reuses its demos
    assert default.backbone.name == "latent_dit" and list(default.backbone.params.patch_size) == [2, 2, 2]
    assert default.stage.finetune.max_minutes == 18 and default.stage.finetune.lr_decay == "cooldown"
    assert default.idm.train.max_steps == 3500 and default.idm.train.codec_round_trip.probability == 0.5
    closing = default.callbacks.aloha_eval
    assert closing.episodes == 10 and closing.policy_factory.policy.candidates == 4
    assert default.reranker.name == "consensus" and list(closing.skip_stages) == ["pretrain", "idm"]
    assert compose_config(tiny=False).backbone.name == "tiny_dit"  # the base config, which TINY and these tests shrink

    # the same composition at tiny size, two steps of each stage and a one-episode K = 4 closing evaluation
    ensure_synthetic_dataset(tmp_path / "demos", episodes=3, num_steps=40)
    tiny = tiny_recipe("callbacks=")
    cfg = compose_config(*tiny, "backbone.autoencoder.max_steps=2", f"data.root={tmp_path / 'demos'}",
                         "data.generate=null", "idm_beside_video=false",  # one thread per test worker (test_beside)
                         "callbacks.aloha_eval.episodes=1", "callbacks.aloha_eval.max_steps=20",
                         "callbacks.aloha_eval.camera_height=24", "callbacks.aloha_eval.camera_width=32",
                         "callbacks.aloha_eval.policy_factory.policy.steps=1", tiny=False, default=True)
    summary = train(cfg, tmp_path / "run")
    assert summary["autoencoder"]["global_step"] == summary["idm"]["global_step"] == 2 and "progress" not in summary
    assert [(s["name"], s["global_step"]) for s in summary["video"]] == [("finetune", 2)]
    assert [(e["stage"], e["policy"]) for e in summary["evaluations"]] == [("finetune", "VidarPolicy")]
    results = json.loads(next((tmp_path / "run/video/finetune/eval").glob("step_*/results.json")).read_text())
    assert len(results["per_episode"][0]["policy"]["chunks"][0]["scores"]) == 4  # K = 4 ranked by consensus
    assert "VidarPolicy on transfer_cube/clean: success rate" in capsys.readouterr().out
    # target=idm on the default: the autoencoder its round trip reads is trained first, as target=all does
    only_idm = train(compose_config(*tiny, "backbone.autoencoder.max_steps=2", f"data.root={tmp_path / 'demos'}",
                                    "data.generate=null", "target=idm", "callbacks.aloha_eval=null", tiny=False,
                                    default=True), tmp_path / "idm_run")
    assert only_idm["autoencoder"]["global_step"] == only_idm["idm"]["global_step"] == 2 and "video" not in only_idm


def test_an_empty_map_override_is_refused_and_null_turns_the_idm_eval_splits_off(run_cli, compose_config, tmp_path):
    result = run_cli("train", "data=sim", "data.idm_eval={}", f"hydra.run.dir={tmp_path}")
    assert result.returncode == 2 and "data.idm_eval={} changes nothing" in result.stderr
    assert "write data.idm_eval=null" in result.stderr and not any(tmp_path.iterdir())
    assert compose_config("data=sim", "data.idm_eval=null", tiny=False).data.idm_eval is None
    assert set(compose_config("data=sim", tiny=False).data.idm_eval) == {"clean", "unseen_background", "randomized"}
