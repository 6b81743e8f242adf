"""The IDM trained beside the video stages (`idm_beside_video=true`): the inverse dynamics model's stage runs in a
second process while this one trains the progress and video stages, each on half of the CPU threads; whichever
ends first hands its threads to the other.

On 2 CPU cores each thread does more work alone in its own process than two threads do together on one model:
a short recipe run finished 1.15 times sooner beside than in order (bench/beside_train.py,
docs/results/training.md). The IDM's stage is the one `target=all` trains in order (`train_idm`): the same
folder, checkpoints, resume and scores; its log is `idm/beside.log` as well as this process's standard error. A
failure of the IDM stops the video stage at its next step with the IDM's error (both resume from their last
checkpoints when the command is run again). A video stage whose closing simulator evaluation decodes with the
run's IDM waits for it before evaluating.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from vidar.embodiment import EmbodimentSpec
from vidar.errors import ConfigError, TrainingError
from vidar.stages import StageResult

log = logging.getLogger(__name__)

BESIDE_LOG = "beside.log"  # in the IDM's stage folder


def thread_split(total: int) -> tuple[int, int]:
    """(the IDM's threads, the video stages') out of `total`: half each, the odd one to the video model."""
    if total < 2:
        raise ConfigError(f"idm_beside_video=true shares the CPU threads between the IDM and the video stages, and "
                          f"this process has {total} (torch.get_num_threads()); give it 2 or more (OMP_NUM_THREADS), "
                          "or set idm_beside_video=false")
    return total // 2, total - total // 2


class TakeThreads(L.Callback):
    """Sets this process's torch threads to `threads` at the first training step after `ready()` is true (the
    other process's stage has ended), once. `wait()`, where given, is called at the end of training, before the
    callbacks after this one (the closing evaluation): it returns once the other stage has ended."""

    def __init__(self, ready: Callable[[], bool], threads: int, wait: Callable[[], Any] | None = None,
                 what: str = "the other stage") -> None:
        self.ready, self.threads, self.wait, self.what = ready, int(threads), wait, what
        self.taken = False

    def _take(self, trainer: L.Trainer) -> None:
        if not self.taken and self.ready():
            torch.set_num_threads(self.threads)
            self.taken = True
            log.info("%s ended: this stage goes on with %d threads from step %d", self.what, self.threads,
                     trainer.global_step)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._take(trainer)

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self._take(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.wait is not None:
            self.wait()
        self._take(trainer)


class IDMBeside:
    """The IDM's stage of a run, training in a second process (started here) on half of this process's threads.

    `finished()` says whether it ended (a TrainingError with its traceback when it failed), `result()` waits for
    its StageResult, `stop()` ends it (its last checkpoint stays to resume from). `video_ended()` hands it all
    the threads for the rest of its stage.
    """

    def __init__(self, cfg: DictConfig, run_dir: Path, spec: EmbodimentSpec) -> None:
        self.total = torch.get_num_threads()
        self.idm_threads, self.video_threads = thread_split(self.total)
        context = multiprocessing.get_context("spawn")  # a fork would copy this process's torch threads and locks
        self._replies, child_end = context.Pipe(duplex=False)
        self._video_ended = context.Event()
        config = OmegaConf.to_container(cfg, resolve=True)  # resolved here: the child has no Hydra context
        self.process = context.Process(
            target=train_idm_in_child, name="vidar-idm",
            args=(config, str(run_dir), spec, self.idm_threads, self.total, child_end, self._video_ended))
        self.started = time.monotonic()
        self.process.start()
        child_end.close()
        torch.set_num_threads(self.video_threads)
        self._result: StageResult | None = None
        self._error: str | None = None
        log.info("idm_beside_video: the IDM trains in process %d on %d thread(s) (its log: %s); the progress and "
                 "video stages here on %d", self.process.pid, self.idm_threads, run_dir / "idm" / BESIDE_LOG,
                 self.video_threads)

    def finished(self) -> bool:
        """Whether the IDM's stage has ended; a TrainingError (every time asked) when it failed."""
        if self._result is not None:
            return True
        alive = self.process.is_alive()  # before reading: a process that ended has sent whatever it sent
        if self._error is None and self._replies.poll():
            status, payload = self._reply()
            if status == "ok":
                self._result = payload
                self.process.join(60)  # it exits once it has sent its result; stop() ends one that hangs on exit
                log.info("idm_beside_video: the IDM's stage ended after %.1f min (step %d)",
                         (time.monotonic() - self.started) / 60, payload.global_step)
                return True
            self._error = payload
        elif self._error is None and not alive:
            self._error = self._died()
        if self._error is not None:
            raise TrainingError(f"the IDM, training beside the video stages (idm_beside_video=true), failed: "
                                f"{self._error}\nRerun the same command to resume both from their last checkpoints")
        return False

    def _reply(self) -> tuple[str, Any]:
        try:
            return self._replies.recv()
        except EOFError:  # it closed its end without a reply: it died
            self.process.join(10)
            return "error", self._died()

    def _died(self) -> str:
        return (f"its process ended with exit code {self.process.exitcode} and no result (killed? out of memory?); "
                f"see idm/{BESIDE_LOG}")

    def result(self) -> StageResult:
        """The IDM's StageResult, waiting for it to end (it takes all threads once the video stages ended)."""
        while not self.finished():
            self._replies.poll(1.0)
        torch.set_num_threads(self.total)
        return self._result

    def video_ended(self) -> None:
        """The video stages are done: the IDM takes every thread for the rest of its stage."""
        self._video_ended.set()

    def stop(self) -> None:
        """End the IDM's process if it still runs (this run failed or was interrupted)."""
        if self.process.is_alive():
            log.info("idm_beside_video: stopping the IDM's process %d (rerun the command to resume it)",
                     self.process.pid)
            self.process.terminate()
            self.process.join(30)
        torch.set_num_threads(self.total)

    def callback(self, wait_at_end: bool) -> TakeThreads:
        """For a video stage's trainer: all threads once the IDM ended; with `wait_at_end`, its end waits for the
        IDM (its closing evaluation decodes with it)."""
        return TakeThreads(self.finished, self.total, wait=self.result if wait_at_end else None,
                           what="the IDM's stage (idm_beside_video)")


def train_idm_in_child(config: dict, run_dir: str, spec: EmbodimentSpec, threads: int, total: int,
                       replies: multiprocessing.connection.Connection, video_ended: Any) -> None:
    """The second process: train the IDM's stage on `threads` threads (`total` once `video_ended` is set) and send
    ("ok", StageResult) or ("error", message with traceback)."""
    from vidar.stages.idm import train_idm
    from vidar.training.settings import TrainSettings

    torch.set_num_threads(threads)
    folder = Path(run_dir) / "idm"
    folder.mkdir(parents=True, exist_ok=True)
    handlers = [logging.FileHandler(folder / BESIDE_LOG), logging.StreamHandler()]
    for handler in handlers:
        handler.setFormatter(logging.Formatter("[idm] [%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
    logging.basicConfig(level=logging.INFO, handlers=handlers, force=True)
    logging.getLogger(__name__).info("the IDM's stage in process %d, on %d of the %d threads", os.getpid(),
                                     torch.get_num_threads(), total)
    try:
        run = TrainSettings.from_config(OmegaConf.create(config))
        L.seed_everything(run.seed, workers=True, verbose=False)
        take = TakeThreads(video_ended.is_set, total, what="the video stages (idm_beside_video)")
        replies.send(("ok", train_idm(run, Path(run_dir), spec, callbacks=[take])))
    except BaseException as error:  # noqa: BLE001 - every failure goes back to the run that waits for it
        logging.getLogger(__name__).exception("the IDM's stage failed")
        replies.send(("error", f"{type(error).__name__}: {error}\n{traceback.format_exc()}"))
        raise SystemExit(1) from None
    finally:
        replies.close()
