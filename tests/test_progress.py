"""The progress reranker: its model's targets, its stage in `train`, its ranking of crafted clips; and the
random pick it is compared with."""

from __future__ import annotations

import json
import math

import pytest
import torch

from vidar import builders
from vidar.checkpoints import save_weights
from vidar.commands.train import train
from vidar.data.clips import FrameDataset
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.progress import ProgressModel, ProgressModule, load_progress_model
from vidar.rerank.base import Candidates, checked_ranking
from vidar.rerank.progress import ProgressReranker
from vidar.rerank.random_pick import RandomReranker


def test_each_frame_is_labelled_with_its_progress_through_the_episode(tmp_path):
    ensure_synthetic_dataset(tmp_path, episodes=2, num_steps=11)
    dataset = FrameDataset(sorted(tmp_path.glob("*.hdf5")), height=24, width=16, stride=1)
    progress = [float(dataset[i]["progress"]) for i in range(len(dataset))]
    assert progress[:11] == pytest.approx([t / 10 for t in range(11)]) and progress[11:] == progress[:11]


def grey(level: float, size=(3, 24, 16)) -> torch.Tensor:
    return torch.full(size, level)


def brightness_model(steps: int = 150) -> ProgressModel:
    """A progress model taught that progress is brightness: a frame of level 2p - 1 is at progress p."""
    torch.manual_seed(0)
    model = ProgressModel(width=4)
    module = ProgressModule(model, lr=1e-2, warmup_steps=0, weight_decay=0.0)
    optimizer = module.configure_optimizers()["optimizer"]
    for _ in range(steps):
        p = torch.rand(32)
        frames = (2 * p - 1)[:, None, None, None].expand(32, 3, 24, 16) + 0.02 * torch.randn(32, 3, 24, 16)
        loss = module.loss({"frame": frames, "progress": p})
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model.eval()


def clip(levels: list[float]) -> torch.Tensor:
    return torch.stack([grey(level) for level in levels])


def test_the_progress_reranker_prefers_the_clip_that_gets_furthest_without_going_back(tmp_path):
    model = brightness_model()
    with torch.no_grad():
        readings = model(torch.stack([grey(-0.8), grey(0.0), grey(0.8)]))
    assert readings[0] < 0.25 and 0.35 < readings[1] < 0.65 and readings[2] > 0.75  # it learned the task
    path = save_weights(ProgressModule(model, 1.0, 0, 0.0), tmp_path / "weights.safetensors", model.identity)

    reranker = ProgressReranker(model=str(path))
    videos = torch.stack([
        clip([-0.8, -0.4, 0.0, 0.2]),   # gets to 0.6 steadily
        clip([-0.8, -0.2, 0.4, 0.6]),   # gets to 0.8 steadily: the best
        clip([-0.8, 0.6, 0.9, 0.0]),    # passes 0.95, then falls back to 0.5
    ])
    ranking = checked_ranking(reranker, Candidates(videos, videos[0, 0], "lift the cube"))
    assert ranking.best == 1
    assert ranking.scores[1] > ranking.scores[0] > ranking.scores[2]
    assert ranking.details[2]["regress"] < -0.3 and ranking.details[1]["regress"] == pytest.approx(0.0, abs=0.02)
    assert ranking.details[1]["progress"] == pytest.approx(0.8, abs=0.1)


def test_the_progress_model_file_is_checked(tmp_path):
    with pytest.raises(ConfigError, match="train one with `python -m vidar train target=progress"):
        load_progress_model(tmp_path / "missing.safetensors")
    other = torch.nn.Linear(2, 2)
    save_weights(other, tmp_path / "idm.safetensors", {"name": "resnet", "params": "{}"})
    with pytest.raises(ConfigError, match="holds weights of resnet, not a progress model"):
        load_progress_model(tmp_path / "idm.safetensors")
    with pytest.raises(ConfigError, match="needs its progress model"):
        ProgressReranker()


def test_a_policy_gives_the_progress_reranker_its_run(tmp_path):
    model = ProgressModel(width=4)
    save_weights(ProgressModule(model, 1.0, 0, 0.0), tmp_path / "progress" / "weights.safetensors", model.identity)
    node = {"name": "progress", "params": {"run": None, "model": None}}
    reranker = builders.build_test_time_reranker(node, run=str(tmp_path))
    assert isinstance(reranker, ProgressReranker) and reranker.path == tmp_path / "progress" / "weights.safetensors"
    assert not isinstance(builders.build_test_time_reranker({"name": "heuristic"}, run=str(tmp_path)), ProgressReranker)


def test_train_target_progress_trains_saves_and_resumes_the_progress_stage(compose_config, tmp_path):
    overrides = ["reranker=progress", "target=progress", "reranker.train.max_steps=30", "reranker.train.width=4",
                 "reranker.train.batch_size=8", "trainer.max_steps=-1", "data.generate.num_steps=30"]
    cfg = compose_config(*overrides, f"data.root={tmp_path / 'demos'}")
    summary = train(cfg, tmp_path / "run")
    assert summary["progress"]["global_step"] == 30 and "video" not in summary and "idm" not in summary
    metrics = [line.split(",") for line in
               (tmp_path / "run" / "progress" / "version_0" / "metrics.csv").read_text().splitlines()]
    header, rows = metrics[0], metrics[1:]
    column = header.index("progress/train_l1")
    losses = [float(r[column]) for r in rows if r[column]]
    assert losses[-1] < losses[0]  # training reduces the loss
    model = load_progress_model(tmp_path / "run" / "progress" / "weights.safetensors")
    assert model.width == 4
    again = train(compose_config(*overrides, f"data.root={tmp_path / 'demos'}"), tmp_path / "run")
    assert again["progress"]["skipped"]  # a finished stage is skipped on a rerun
    with pytest.raises(ConfigError, match="target=progress trains the progress reranker's model; choose it"):
        train(compose_config("target=progress"), tmp_path / "other")
    stage = json.loads((tmp_path / "run" / "progress" / "stage.json").read_text())
    assert stage["global_step"] == 30


def test_the_random_pick_is_seeded_and_uses_every_index():
    videos = torch.zeros(4, 3, 3, 8, 8)
    candidates = Candidates(videos, videos[0, 0], "x")
    picks = [RandomReranker(seed=3).rank(candidates).best for _ in range(3)]
    assert len(set(picks)) == 1  # the same seed, the same first pick
    reranker = RandomReranker(seed=3)
    many = [reranker.rank(candidates).best for _ in range(200)]
    assert set(many) == {0, 1, 2, 3} and max(many.count(k) for k in range(4)) < 80
    assert reranker.fork().rank(candidates).best == picks[0]


def test_the_cpu_policy_experiment_composes_and_runs_two_steps_of_every_stage(compose_config, tmp_path, capsys):
    from conftest import load_bench, tiny_recipe

    tiny = tiny_recipe()  # the experiment has no pre-training mixture and chooses latent_dit itself
    tiny.append("idm_beside_video=false")  # one thread per test worker; tests/test_beside.py trains beside
    ensure_synthetic_dataset(tmp_path / "demos", episodes=3, num_steps=40)  # for the simulator's demonstrations
    with pytest.raises(ConfigError, match=r"data generate \(kind=synthetic\) has keys .* that its generator does not"):
        train(compose_config(*tiny, "experiment=cpu_policy", f"data.root={tmp_path / 'other'}",
                             "data.generate.kind=synthetic", "callbacks.aloha_eval=null", tiny=False),
              tmp_path / "other_run")
    cfg = compose_config(*tiny, "backbone.autoencoder.max_steps=2", "experiment=cpu_policy", f"data.root={tmp_path / 'demos'}", "data.generate=null",
                         "callbacks.aloha_eval=null", "reranker.train.width=4",
                         "idm.train.codec_round_trip.probability=0.5", tiny=False)
    assert cfg.reranker.name == "progress" and list(cfg.stage) == ["finetune"] and cfg.data.fps == 5
    assert cfg.backbone.name == "latent_dit"
    # the recipe: two frames a token, 90 minutes of video training ending in a cool-down, the 8,000-step IDM beside it
    recipe = compose_config("experiment=cpu_policy", tiny=False)
    assert list(recipe.backbone.params.patch_size) == [2, 2, 2] and recipe.stage.finetune.max_minutes == 90
    assert recipe.stage.finetune.lr_decay == "cooldown" and recipe.stage.finetune.lr_cooldown == 0.2
    assert recipe.idm_beside_video and recipe.idm.train.max_steps == 8000 and recipe.idm.train.codec_round_trip.precompute
    # its closing evaluation: K = 1 (K = 4 did not pay, docs/results/policy.md) on 20 seeds; the progress model
    # is still trained, for the K = 4 rows that eval and bench/rerank_oracle.py run on the same run
    closing = recipe.callbacks.aloha_eval
    assert closing.policy_factory.policy.candidates == 1 and closing.episodes == 20
    assert list(closing.skip_stages) == ["pretrain", "idm"]  # no replay evaluation: its minutes go to the video stage
    summary = train(cfg, tmp_path / "run")
    assert summary["idm"]["global_step"] == 2 and summary["progress"]["global_step"] == 2
    assert summary["autoencoder"]["global_step"] == 2
    assert list(summary).index("autoencoder") < list(summary).index("idm")  # the IDM trains on its round trip
    assert [(s["name"], s["global_step"]) for s in summary["video"]] == [("finetune", 2)]
    assert (tmp_path / "run" / "progress" / "weights.safetensors").is_file()

    # bench/idm_decoding_gap.py on the run: its IDM on real, codec round-tripped and imagined held-out frames
    bench = load_bench("idm_decoding_gap")
    info, table = bench.measure(str(tmp_path / "run"), {"run": str(tmp_path / "run"), "same": str(tmp_path / "run")},
                                per_episode=2, steps=2, strengths=(0.5,), windows=(1, 3))
    assert table["same"].pop("imagined - run") == (0.0, 0.0, 0.0)  # the same IDM, paired on the same frames
    assert info["clips"] == 4 and math.isfinite(info["psnr"])  # 2 clips of each of the 2 held-out episodes
    # smoothing over 1 frame changes nothing: the first frame's read is put in front and dropped again
    assert table["run"].pop("imagined smooth1 - imagined") == (0.0, 0.0, 0.0)
    assert table["run"]["imagined smooth1"] == pytest.approx(table["run"]["imagined"], abs=1e-6)
    assert table["run"]["real smooth1"] == pytest.approx(table["run"]["real"], abs=1e-6)
    change, low, high = table["run"].pop("imagined smooth3 - imagined")
    assert low <= change <= high and change == pytest.approx(table["run"]["imagined smooth3"] - table["run"]["imagined"],
                                                                abs=1e-6)
    assert list(table["run"]) == ["real", "codec", "reimagined 0.5", "imagined", "real smooth1", "imagined smooth1",
                                  "real smooth3", "imagined smooth3"]
    assert all(math.isfinite(v) for v in table["run"].values())
    assert list(info["psnr_versions"]) == ["codec", "reimagined 0.5", "imagined"]
    # its paired comparison of video models: the same model against itself imagines the same frames, seed by seed
    rows = bench.compare_video_models(str(tmp_path / "run"), {"same": str(tmp_path / "run")}, per_episode=2,
                                      samples=2, steps=2)
    assert math.isfinite(rows["run"]["psnr"]) and math.isfinite(rows["run"]["l1"])
    assert rows["same"]["psnr"] == rows["run"]["psnr"] and rows["same"]["l1"] == rows["run"]["l1"]
    assert (rows["same"]["psnr_diff"], rows["same"]["psnr_lo"], rows["same"]["psnr_hi"]) == (0.0, 0.0, 0.0)
    # and the recall baseline: each held-out clip's nearest training clip, among 3 starts of the one training episode
    library = bench.training_clips(str(tmp_path / "run"), cfg, 3)
    assert len(library) == 3 and all(library[i]["clip_key"] != library[0]["clip_key"] for i in (1, 2))
    rows = bench.compare_video_models(str(tmp_path / "run"), {}, per_episode=2, steps=2, nearest=3)
    rows_val_l1, recall = rows["run"]["l1"], rows["nearest demonstration"]
    assert recall["l1"] > 0 and math.isfinite(recall["psnr"]) and "l1_nearest" not in recall
    assert recall["l1_diff"] == pytest.approx(recall["l1"] - rows["run"]["l1"])  # paired against run, clip by clip
    assert math.isfinite(rows["run"]["psnr_nearest"]) and rows["run"]["l1_nearest"] > 0
    # and on the clips it trained on: 2 starts of the one training episode
    rows = bench.compare_video_models(str(tmp_path / "run"), {"same": str(tmp_path / "run")}, per_episode=2, steps=2,
                                      which="train")
    assert math.isfinite(rows["run"]["l1"]) and rows["same"]["l1_diff"] == 0.0
    assert rows["run"]["l1"] != rows_val_l1  # other clips than the held-out ones
    with pytest.raises(SystemExit, match="recall each clip itself"):
        bench.compare_video_models(str(tmp_path / "run"), {}, per_episode=2, steps=2, nearest=3, which="train")
    capsys.readouterr()
    bench.main(["--run", str(tmp_path / "run"), "--clips", "2", "--steps", "2", "--nearest", "3"])
    printed = capsys.readouterr().out.splitlines()
    recall_line = next(line for line in printed if line.startswith("| nearest demonstration (recorded) |"))
    assert recall_line.count("|") == 8 and recall_line.endswith("| - | - |")  # no nearest-clip scores of its own
    assert next(line for line in printed if line.startswith("| video model |")).count("|") == 8

    # bench/video_batch_speed.py on the run: a copy of its video model per batch size, trained on cached latents
    from vidar.runs import load_video
    from vidar.video.cache import EncodingCache

    speed = load_bench("video_batch_speed")
    module, _ = load_video(tmp_path / "run", device="cpu")
    items = list(bench.training_clips(str(tmp_path / "run"), cfg, speed.CLIPS_PER_EPISODE))
    cache = EncodingCache(tmp_path / "speed_cache", "speed")
    speed.warm_cache(module, items, cache, 2)
    trainee = speed.Trainee(module, items, 2, cache)

    def no_encoder(video):
        raise AssertionError("a timed step ran the frozen autoencoder: its latents should come from the cache")

    trainee.module.backbone.encode = no_encoder
    before = {k: v.clone() for k, v in module.state_dict().items()}
    assert math.isfinite(trainee.step()) and trainee.clips_seen == 2
    trained = trainee.module.state_dict()
    assert any(not torch.equal(trained[k], v) for k, v in before.items())  # the copy took an optimizer step
    assert all(torch.equal(module.state_dict()[k], v) for k, v in before.items())  # the run's own model did not
    rows = speed.measure(str(tmp_path / "run"), [1, 2], steps=1, rounds=2)
    assert [r["batch"] for r in rows] == [1, 2] and rows[0]["step_ratio"] == 1.0 and len(rows[1]["rounds"]) == 2
    assert rows[1]["clips_per_s"] == pytest.approx(2 / rows[1]["s_per_step"])
    assert rows[1]["clips_ratio"] == pytest.approx(2 / rows[1]["step_ratio"])
    with pytest.raises(SystemExit, match="fewer than the batch of 5"):
        speed.measure(str(tmp_path / "run"), [5], steps=1, rounds=1)
    capsys.readouterr()
    speed.main(["--run", str(tmp_path / "run"), "--batches", "1,2", "--steps", "1", "--rounds", "1"])
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    assert printed[0].startswith("| model |") and [line.split("|")[3].strip() for line in printed[1:]] == ["1", "2"]
    # another size: the run's config with other backbone.params, freshly initialised, timed beside the run's
    sized = speed.sized_model(str(tmp_path / "run"), cfg, {"dim": 32, "heads": 2})
    assert sized.backbone.dit.dim == 32 and speed.trainable_millions(sized) < speed.trainable_millions(module)
    fresh = speed.sized_model(str(tmp_path / "run"), cfg, {"depth": 1}).state_dict()  # the run's own size, not its weights
    blocks = [k for k in before if "dit.blocks" in k and k.endswith(".weight") and before[k].dim() == 2]
    assert blocks and all(fresh[k].shape == before[k].shape and not torch.equal(fresh[k], before[k]) for k in blocks)
    codec = module.backbone.codec.state_dict()  # the run's frozen autoencoder
    assert all(torch.equal(v, codec[k]) for k, v in sized.backbone.codec.state_dict().items())
    rows = speed.measure(str(tmp_path / "run"), [2], steps=1, rounds=1, sizes={"d32": {"dim": 32, "heads": 2}})
    assert [(r["size"], r["batch"]) for r in rows] == [("run", 2), ("d32", 2)] and rows[0]["step_ratio"] == 1.0
    assert rows[1]["params_m"] < rows[0]["params_m"]
    with pytest.raises(SystemExit, match=r"has no params \['width'\]; its params are"):
        speed.sized_model(str(tmp_path / "run"), cfg, {"width": 4})

    # bench/candidate_spread.py on the run: K candidates per clip under each sampler setting, paired per clip
    spread = load_bench("candidate_spread")
    settings = [("euler", "euler", 0.0), ("again", "euler", 0.0), ("eta1", "euler", 1.0)]
    table, info = spread.measure(str(tmp_path / "run"), settings, candidates=2, per_episode=2, steps=2,
                                 rerankers=("progress", "random"))
    assert info["clips"] == 4 and "l1_pick_progress - l1_mean" in table["eta1"]
    assert all(table["again"][f"{m} - euler"] == (0.0, 0.0, 0.0) for m in spread.METRICS)  # seeded: the same
    assert table["eta1"]["spread_pct"] != table["euler"]["spread_pct"]  # the step noise changes the candidates
    for row in table.values():
        assert row["l1_best"] <= min(row["l1_pick_progress"], row["l1_pick_random"], row["l1_mean"])
        assert row["spread_pct"] >= 0
