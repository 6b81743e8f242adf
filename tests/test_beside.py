"""`idm_beside_video=true`: the IDM's stage in a second process beside the video stages (vidar.stages.beside)."""

import json
from types import SimpleNamespace

import pytest
import torch

from vidar.commands.train import train
from vidar.errors import ConfigError, TrainingError
from vidar.stages.beside import TakeThreads, thread_split


@pytest.fixture
def two_threads():
    """This process on 2 torch threads (pytest-xdist gives each worker 1), as on 2 cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_the_idm_trains_in_a_second_process_with_its_own_log_and_a_rerun_skips_both(compose_config, tmp_path,
                                                                                    two_threads):
    cfg = compose_config("stage=[finetune]", "idm_beside_video=true", "trainer.max_steps=-1",
                         "idm.train.max_steps=6", "stage.finetune.max_steps=3")
    summary = train(cfg, tmp_path)
    assert summary["idm"]["global_step"] == 6 and summary["video"][0]["global_step"] == 3
    for weights in ("idm/weights.safetensors", "video/finetune/weights.safetensors"):
        assert (tmp_path / weights).exists()
    assert json.loads((tmp_path / "idm/metrics.json").read_text())  # scored on its splits, as in order
    log = (tmp_path / "idm/beside.log").read_text()  # the second process's own log
    assert "[idm]" in log and "stage idm: starting" in log
    assert "on 1 of the 2 threads" in log  # the IDM's share (the hand-over: the test below)
    assert torch.get_num_threads() == 2  # every thread back once the IDM ended
    again = train(cfg, tmp_path)  # a rerun skips both stages, the IDM's in its process
    assert again["idm"]["skipped"] and again["video"][0]["skipped"]
    assert "stage idm is finished" in (tmp_path / "idm/beside.log").read_text()


def test_a_failing_idm_stops_the_video_stage_with_its_error(compose_config, tmp_path, two_threads):
    cfg = compose_config("stage=[finetune]", "idm_beside_video=true", "trainer.max_steps=-1",
                         "+idm.params.no_such_parameter=1",  # refused when the IDM is built, in its process
                         "stage.finetune.max_steps=100000", "stage.finetune.max_minutes=10")
    with pytest.raises(TrainingError, match="the IDM, training beside the video stages .* failed: .*no_such_parameter"):
        train(cfg, tmp_path)
    assert not (tmp_path / "video/finetune/weights.safetensors").exists()  # stopped, not run to its end
    assert "no_such_parameter" in (tmp_path / "idm/beside.log").read_text()


@pytest.mark.parametrize("overrides, message", [
    (["trainer=ddp"], "it needs trainer=cpu"),
    (["callbacks=sim_eval", "callbacks.aloha_eval.every_n_steps=10"], "every_n_steps=10 evaluates the policy during"),
])
def test_a_run_the_idm_cannot_train_beside_is_refused_before_it_starts(compose_config, tmp_path, two_threads,
                                                                      overrides, message):
    with pytest.raises(ConfigError, match=message):
        train(compose_config("idm_beside_video=true", *overrides), tmp_path)
    assert not (tmp_path / "idm").exists()


def test_a_target_that_trains_one_model_trains_it_here(compose_config, tmp_path):
    # an experiment may set idm_beside_video=true; target=idm (or video, progress, bc) trains one model, in this
    # process, on this worker's one thread
    summary = train(compose_config("idm_beside_video=true", "target=idm", "idm.train.max_steps=2"), tmp_path)
    assert summary["idm"]["global_step"] == 2 and "video" not in summary
    assert (tmp_path / "idm/weights.safetensors").exists() and not (tmp_path / "idm/beside.log").exists()


def test_one_thread_has_nothing_to_share(compose_config, tmp_path):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with pytest.raises(ConfigError, match="this process has 1 .* give it 2 or more"):
            train(compose_config("idm_beside_video=true"), tmp_path)
    finally:
        torch.set_num_threads(before)
    assert thread_split(2) == (1, 1) and thread_split(5) == (2, 3)


def test_a_stage_takes_the_threads_once_the_other_ended_and_waits_for_it_at_its_end(two_threads):
    ended, waited = [False], []
    take = TakeThreads(lambda: ended[0], 5, wait=lambda: waited.append(True))
    trainer, module = SimpleNamespace(global_step=3), None
    take.on_train_start(trainer, module)
    take.on_train_batch_start(trainer, module, None, 0)
    assert torch.get_num_threads() == 2 and not take.taken
    ended[0] = True
    take.on_train_batch_start(trainer, module, None, 1)
    assert torch.get_num_threads() == 5 and take.taken
    take.on_train_end(trainer, module)
    assert waited == [True]
