"""`python -m vidar train`: the inverse dynamics model, then the video model stage by stage, then the policy's score."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable

import lightning as L
import torch
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf, open_dict

from vidar import builders
from vidar.atomic import write_json
from vidar.backbones.frame_autoencoder import RUN_FOLDER
from vidar.checkpoints import RUN_CONFIG, WEIGHTS
from vidar.data.sources import target_embodiment
from vidar.embodiment import EmbodimentSpec, is_simulator
from vidar.errors import ConfigError
from vidar.idm.codec_round_trip import reads_run_codec, require_codec
from vidar.runs import EMBODIMENT_RECORD
from vidar.stages.autoencoder import train_autoencoder
from vidar.stages.bc import train_bc
from vidar.stages.beside import IDMBeside, thread_split
from vidar.stages.idm import require_video_run, train_idm
from vidar.stages.progress import train_progress
from vidar.stages.video import train_video
from vidar.training.distributed import require_strategy
from vidar.training.settings import TrainSettings, VideoStage

log = logging.getLogger(__name__)

def evaluations(run_dir: Path) -> list[dict[str, Any]]:
    """The latest simulator evaluation of each stage of a run (the callback's eval/step_*/results.json)."""
    found = []
    for folder in [run_dir / "idm", run_dir / "bc", *sorted((run_dir / "video").glob("*"))]:
        latest = sorted(folder.glob("eval/step_*/results.json"))
        if latest:
            results = json.loads(latest[-1].read_text())
            found.append({"stage": folder.name, "folder": str(latest[-1].parent), **{
                k: results[k] for k in ("policy", "task", "split", "episodes", "success_rate")}})
    return found


def for_embodiment(cfg: DictConfig, spec: EmbodimentSpec) -> None:
    """Fit the run's config to its target embodiment: the IDM's action size, and no simulator work for a robot the
    ALOHA simulator does not run (its held-out splits, its evaluation callback, simulator-made pre-training
    sources are dropped, each with one line saying why)."""
    with open_dict(cfg):
        params = cfg.idm.setdefault("params", {})
        if params.get("action_dim") is None:
            params.action_dim = spec.action_dim
        elif int(params.action_dim) != spec.action_dim:
            raise ConfigError(f"idm.params.action_dim={params.action_dim} but the target embodiment {spec.name!r} has "
                              f"{spec.action_dim} actions ({', '.join(spec.action_names[:4])}, ...); leave "
                              "idm.params.action_dim=null to take the target's")
        if spec.action_dim < 1 and cfg.target in ("idm", "bc", "all"):
            raise ConfigError(f"the target data ({cfg.data.root}) stores no actions, so no IDM can learn them; train "
                              "the video model only (target=video), or point data.root at episodes with actions")
        if is_simulator(spec):
            return
        why = f"the target embodiment {spec.name!r} is not the simulator's ({cfg.data.root})"
        if (cfg.get("callbacks") or {}).get("aloha_eval") is not None:
            log.info("no ALOHA simulator evaluation: %s", why)
            cfg.callbacks.aloha_eval = None
        if cfg.data.get("idm_eval"):
            log.info("no simulator held-out IDM splits (data.idm_eval): %s", why)
            cfg.data.idm_eval = None
        mixture = list(cfg.data.get("mixture") or [])
        kept = [s for s in mixture if ((s.get("generate") or {}).get("kind")) != "sim"]
        if len(kept) < len(mixture):
            log.info("pre-training leaves out %d simulator-made ALOHA source(s) of data.mixture: %s (list them in "
                     "data.mixture with their `generate` to pre-train on them anyway, after collecting them with "
                     "`python -m vidar collect`)", len(mixture) - len(kept), why)
            cfg.data.mixture = kept
        if not kept and "pretrain" in (cfg.get("stage") or {}) and cfg.stage.pretrain.get("data") == "mixture":
            log.info("no pre-training stage: data.mixture is empty for %s", spec.name)
            del cfg.stage["pretrain"]


def needs_simulator(cfg: DictConfig) -> bool:
    """Whether the run renders in the MuJoCo simulator: its evaluation callback, or data it must collect first."""
    if (cfg.get("callbacks") or {}).get("aloha_eval") is not None:
        return True
    sources = [cfg.data, *(cfg.data.get("mixture") or []), *(cfg.data.get("idm_eval") or {}).values()]
    return any((s.get("generate") or {}).get("kind") == "sim" and not Path(str(s.root)).expanduser().is_dir()
               for s in sources if s.get("root") is not None)


def require_simulator() -> None:
    """A ConfigError saying how to fix it when MuJoCo cannot be imported or cannot render offscreen."""
    try:
        from vidar.sim.env import check_rendering
    except (ImportError, RuntimeError) as err:  # mujoco refuses a bad MUJOCO_GL on import
        raise ConfigError(f"this run renders in the MuJoCo simulator, which cannot be imported ({err}); set MUJOCO_GL"
                          "=egl or osmesa, or drop the simulator evaluation (callbacks=default)") from err
    check_rendering()


def preflight(run: TrainSettings) -> None:
    """Check what every stage of the run needs before the first starts, so a run that cannot finish stops in
    seconds with the error it would reach later: the backbone's weights folder and its parts (without loading
    them), and each pre-training source's folder (or how to make it). The simulator is tried once the config
    fits the embodiment (`needs_simulator`)."""
    if run.target not in ("video", "all"):
        return
    from vidar import registry

    factory = registry.load("backbone", run.backbone.name)
    check = getattr(factory, "preflight", None)
    if callable(check):
        check(**(builders.plain(run.backbone.get("params")) or {}))
    for stage in run.stages:
        if stage.data != "mixture":
            continue
        for source in run.data.get("mixture") or []:
            root = Path(str(source.root)).expanduser()
            if not source.get("generate") and not root.is_dir():
                raise ConfigError(f"stage {stage.name} trains on data.mixture, whose source {root} does not exist and "
                                  "has no `generate`; download it there, fix its root, or leave the stage out")


def beside_callbacks(beside: IDMBeside | None, run: TrainSettings) -> Callable[[VideoStage], list[L.Callback]] | None:
    """A video stage's callbacks while the IDM trains beside it: all threads once the IDM ended, and a wait for it
    before the stage's closing simulator evaluation, which decodes with it."""
    if beside is None:
        return None
    evaluation = run.runner.callbacks.get("aloha_eval")
    skipped = set((evaluation or {}).get("skip_stages") or [])
    return lambda stage: [beside.callback(wait_at_end=evaluation is not None and stage.name not in skipped)]


def idm_needs_own_codec(checked: TrainSettings) -> bool:
    """target=idm with the codec round trip on and no autoencoder file given: the run trains its own first (as
    target=all does), so that `python -m vidar train target=idm` works on the embedded default."""
    return checked.target == "idm" and reads_run_codec(checked.idm_train.codec_round_trip)


def train(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Train what `cfg.target` names, in `run_dir`; returns (and writes) a summary.

    The config is checked and typed (`TrainSettings`) before anything is collected; once it fits the target
    embodiment (`for_embodiment`), its settings are what the stages receive.
    """
    require_strategy(cfg.trainer.get("strategy"))
    checked = TrainSettings.from_config(cfg)
    preflight(checked)  # before any data is collected or any stage trains
    if checked.idm_beside_video:
        thread_split(torch.get_num_threads())  # a ConfigError with fewer than 2 threads to share
    if checked.target in ("idm", "all"):  # the IDM's codec round trip: this run's autoencoder, trained first, or a file
        require_codec(checked.idm_train.codec_round_trip, run_dir, trained_first=checked.autoencoder is not None)
        require_video_run(checked.idm_train.reimagined)  # its video run must exist now: it is not trained here
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    run_dir.mkdir(parents=True, exist_ok=True)
    spec = target_embodiment(cfg.data)  # collects the target's episodes first when they are missing
    for_embodiment(cfg, spec)
    codec = checked.autoencoder if checked.target in ("video", "all") or idm_needs_own_codec(checked) else None
    if codec is not None:  # a latent backbone's codec trained by this run: its file is the backbone's `pretrained`
        with open_dict(cfg):
            cfg.backbone.pretrained = str((run_dir / RUN_FOLDER / WEIGHTS).resolve())
    run = TrainSettings.from_config(cfg)  # the settings of the config fitted to the embodiment and the run folder
    if needs_simulator(cfg):  # once the config fits the embodiment: a robot the simulator does not run needs none
        require_simulator()
    if rank_zero_only.rank == 0:  # written first, so a run still training can be generated from and evaluated
        OmegaConf.save(cfg, run_dir / RUN_CONFIG, resolve=False)
        write_json(run_dir / EMBODIMENT_RECORD, spec.to_dict())
    summary: dict[str, Any] = {"target": run.target, "run_dir": str(run_dir)}
    if run.target == "bc":
        summary["bc"] = train_bc(run, run_dir, spec).as_dict()
    if codec is not None:  # first: the IDM may train on its round trip (idm.train.codec_round_trip)
        r = train_autoencoder(run, codec, run_dir, spec)
        summary["autoencoder"] = r.as_dict()
    beside = IDMBeside(cfg, run_dir, spec) if run.idm_beside_video else None
    try:
        if run.target in ("idm", "all") and beside is None:  # before the video stages: their evaluation decodes with it
            summary["idm"] = train_idm(run, run_dir, spec).as_dict()
        if run.progress is not None and run.target in ("progress", "all"):  # before the video stages: they rank with it
            summary["progress"] = train_progress(run, run_dir, spec).as_dict()
        if run.target in ("video", "all"):
            summary["video"] = [r.as_dict() for r in train_video(run, run_dir, beside_callbacks(beside, run))]
        if beside is not None:
            beside.video_ended()
            summary["idm"] = beside.result().as_dict()
    finally:
        if beside is not None:
            beside.stop()
    if rank_zero_only.rank == 0:  # one writer under DDP
        summary["evaluations"] = evaluations(run_dir)
        write_json(run_dir / "train_summary.json", summary)
        for line in summary["evaluations"]:
            print(f"{line['policy']} on {line['task']}/{line['split']}: success rate {line['success_rate']:.2f} over "
                  f"{line['episodes']} episodes (rollout videos: {line['folder']}/videos)")
    return summary
