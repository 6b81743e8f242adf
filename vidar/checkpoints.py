"""A run's files on disk: its saved config, stage weights (safetensors) and Lightning checkpoints.

`weights.safetensors` holds a finished stage's weights with an identity (what model they belong to:
plugin name and params), `checkpoints/last.ckpt` the stage still training (a file, or the folder a
sharded strategy writes). Training (`vidar.stages`) writes them; `vidar.runs` loads them back.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections import Counter
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from safetensors.torch import load_model, save_file, save_model

from vidar.atomic import atomic_path
from vidar.errors import ConfigError

log = logging.getLogger(__name__)

WEIGHTS = "weights.safetensors"
LAST = Path("checkpoints") / "last.ckpt"
RUN_CONFIG = "config.yaml"


def read_run_config(run: Path, option: str) -> DictConfig:
    """The composed config a `python -m vidar train` run saved; `option` names the key that gave `run`."""
    config = run / RUN_CONFIG
    if not config.is_file():
        raise ConfigError(f"{option}={run} has no {RUN_CONFIG}; give the folder of a `python -m vidar train` run")
    return OmegaConf.load(config)


IDENTITY_KEY = "vidar_identity"

RUNTIME_PARAMS = frozenset({"pretrained", "gradient_checkpointing", "dtype"})
"""Params that change where weights come from or how they run, not their shapes or meaning."""


def same_model(stored: dict[str, str] | None, identity: dict[str, str]) -> bool:
    """Whether two identities ({name, params as JSON}) name the same model, ignoring RUNTIME_PARAMS."""

    def essence(ident: dict[str, str]) -> tuple[str | None, dict]:
        try:
            params = json.loads(ident.get("params") or "{}")
        except (TypeError, ValueError):
            params = {"<unparsed>": ident.get("params")}
        return ident.get("name"), {k: v for k, v in params.items() if k not in RUNTIME_PARAMS}

    return stored is not None and essence(stored) == essence(identity)


def checkpoint_metadata(path: Path) -> dict:
    """What a Lightning checkpoint holds besides tensors: a file, or the folder a sharded strategy writes.

    FSDP's sharded checkpoints keep it in `<folder>/meta.pt`, DeepSpeed's in
    `<folder>/<tag>/mp_rank_00_model_states.pt` (with the module's weights, loaded here only as tensors).
    """
    if path.is_dir():
        candidates = [path / "meta.pt", *sorted(path.glob("*/mp_rank_00_model_states.pt")),
                      *sorted(path.glob("*/zero_pp_rank_0_mp_rank_00_model_states.pt"))]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise ConfigError(f"{path} is a folder but neither an FSDP sharded checkpoint (meta.pt) nor a DeepSpeed "
                              "one (<tag>/mp_rank_00_model_states.pt); move it away to restart the stage")
        path = found
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # truncated or not a checkpoint at all
        raise ConfigError(f"{path} is not a readable Lightning checkpoint ({exc}); move it away to restart "
                          "the stage from its beginning") from exc


def checkpoint_weights(path: Path, module: torch.nn.Module, checkpoint: dict | None = None) -> dict[str, torch.Tensor]:
    """The module weights of a Lightning checkpoint of `module`, read without its optimizer state.

    A file (one rank's full state): its `state_dict`, memory-mapped. An FSDP sharded folder: the `model.*`
    entries of its distributed checkpoint, read into a copy of `module`'s state dict (no process group
    needed). A DeepSpeed folder: `<tag>/mp_rank_00_model_states.pt`'s `module` (ZeRO 1-2 keep the whole
    weights there; ZeRO-3 keeps only placeholders, so its shards are gathered with DeepSpeed's own
    `get_fp32_state_dict_from_zero_checkpoint`). `checkpoint` is what `checkpoint_metadata(path)` read, when
    the caller has it: the file is then not read again.
    """
    if (path / "meta.pt").is_file():
        from torch.distributed.checkpoint import FileSystemReader, load

        state = {"model": {k: v.detach().clone() for k, v in module.state_dict().items()}}
        with warnings.catch_warnings():  # "assuming the intent is to load in a single process": it is
            warnings.filterwarnings("ignore", message=".*load in a single process")
            load(state, storage_reader=FileSystemReader(str(path)), no_dist=True)
        return state["model"]
    checkpoint = checkpoint_metadata(path) if checkpoint is None else checkpoint
    if not path.is_dir():
        return checkpoint["state_dict"]
    weights = {k.removeprefix("_forward_module."): v for k, v in (checkpoint.get("module") or {}).items()}
    if all(k in weights and weights[k].shape == v.shape for k, v in module.state_dict().items()):
        return weights
    try:  # ZeRO-3: placeholders in the model states, the weights sharded over the optimizer files
        from deepspeed.utils.zero_to_fp32 import get_fp32_state_dict_from_zero_checkpoint
    except ImportError as exc:
        raise ConfigError(f"{path} is a DeepSpeed ZeRO-3 checkpoint, whose weights are sharded; reading them needs "
                          'DeepSpeed (pip install "vidar[deepspeed]"), or wait for the stage to write '
                          f"{WEIGHTS}") from exc
    tag = next(path.glob("*/*model_states.pt")).parent.name
    weights = get_fp32_state_dict_from_zero_checkpoint(str(path), tag=tag)
    return {k.removeprefix("_forward_module."): v for k, v in weights.items()}


def check_checkpoint(path: Path, identity: dict[str, str], checkpoint: dict | None = None,
                     module: torch.nn.Module | None = None) -> int:
    """The global step of a Lightning checkpoint of this stage; a checkpoint of another model is a ConfigError.

    Resuming a run folder with another backbone (or IDM, or their params) would otherwise fail deep in
    `load_state_dict` with a list of key names, or, for same-shaped models, load silently. Sharded
    checkpoints (folders) are read through their metadata file; Lightning loads them itself. `checkpoint`:
    what `checkpoint_metadata(path)` read, when the caller has it. With `module`, a checkpoint file whose
    weights are not the module's (the same backbone, but trained with parts the module lacks or without parts
    it has, such as `video.state_conditioning`'s state encoder) is a ConfigError too, naming those parts.
    """
    checkpoint = checkpoint_metadata(path) if checkpoint is None else checkpoint
    stored = checkpoint.get(IDENTITY_KEY)
    if stored is not None and not same_model(stored, identity):
        raise ConfigError(
            f"{path} is a checkpoint of {stored}, not of {identity}; resume with the config that made it "
            "(same backbone / idm and params) or start a new run folder (another hydra.run.dir)"
        )
    weights = checkpoint.get("state_dict")
    if module is not None and isinstance(weights, dict):
        difference = key_difference(set(weights), set(module.state_dict()))
        if difference:
            raise ConfigError(
                f"{path} does not hold this model's weights ({difference}); resume with the config that made it "
                "(e.g. the same video.state_conditioning) or start a new run folder (another hydra.run.dir)"
            )
    return int(checkpoint.get("global_step", 0))


def key_difference(stored: set[str], expected: set[str]) -> str:
    """Which parts of a model one set of weight names has and the other lacks, by their first name component
    ("only in the checkpoint: state_encoder.* (6 tensors)"); empty when the names are the same."""

    def parts(keys: set[str]) -> str:
        counts = Counter(key.split(".")[0] for key in keys)
        return ", ".join(f"{part}.* ({n} tensor{'s' * (n > 1)})" for part, n in sorted(counts.items()))

    extra, missing = stored - expected, expected - stored
    return "; ".join(filter(None, [extra and f"only in the checkpoint: {parts(extra)}",
                                   missing and f"only in the model: {parts(missing)}"]))


def save_weights(
    module: torch.nn.Module, path: Path, identity: dict[str, str], state: dict[str, torch.Tensor] | None = None
) -> Path:
    """Save a module's weights with an identity (what model they belong to), atomically.

    `state` is the module's full state dict when the module itself holds only shards of it (FSDP, ZeRO-3:
    `full_state_dict` gathers it); tied weights are stored once either way.
    """
    metadata = {"vidar": json.dumps(identity, sort_keys=True)}
    with atomic_path(path) as tmp:
        if state is None:
            save_model(module, str(tmp), metadata=metadata)
        else:
            tied = tied_copies(module)
            save_file({k: v.detach().cpu().contiguous().clone() for k, v in state.items() if k not in tied}, str(tmp),
                      metadata=metadata)
    return path


def tied_copies(module: torch.nn.Module) -> set[str]:
    """Names of parameters that are another, earlier-named parameter (tied weights, e.g. T5's embeddings)."""
    first: dict[int, str] = {}
    copies = set()
    for name, parameter in module.named_parameters(remove_duplicate=False):
        if id(parameter) in first:
            copies.add(name)
        else:
            first[id(parameter)] = name
    return copies


def stored_identity(path: Path) -> dict[str, str]:
    """The identity a weights file was saved with by `save_weights` ({} for a file without one)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        return json.loads((handle.metadata() or {}).get("vidar", "{}"))


def load_weights(module: torch.nn.Module, path: Path, identity: dict[str, str]) -> None:
    """Load weights saved by `save_weights`, refusing weights of another model instead of a partial load."""
    stored = stored_identity(path)
    if not same_model(stored, identity):
        raise ConfigError(
            f"{path} holds weights of {stored or 'an unknown model'}, not of {identity}; "
            "use the same backbone/idm config as the run that made it, or start a new run folder"
        )
    missing, unexpected = load_model(module, str(path), strict=True)
    if missing or unexpected:
        raise ConfigError(f"{path} does not match the model: missing {missing}, unexpected {unexpected}")
