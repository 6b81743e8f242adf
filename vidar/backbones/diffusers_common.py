"""Helpers shared by the diffusers-based backbones: offline loading of one model folder, tiny tokenizers."""

from __future__ import annotations

import logging
import re
import string
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import torch
from diffusers.utils import is_accelerate_available
from safetensors.torch import load_file
from torch import Tensor, nn
from transformers import PreTrainedTokenizerFast

from vidar.backbones.base import Backbone
from vidar.errors import ConfigError

log = logging.getLogger(__name__)

Model = TypeVar("Model", bound=nn.Module)

#: text the tiny tokenizers learn from: vidar's prompt template (`vidar.data.observation`) and task words
PROMPT_CORPUS = (
    "The whole scene is in a realistic, industrial art style with three views: a fixed rear camera, a movable "
    "left arm camera, and a movable right arm camera. The aloha robot is currently performing the following "
    "task: pick up the cube, place it in the box, transfer the block, insert the peg, open close push pull",
)


def load_local_parts(
    folder: str | Path | None, loaders: dict[str, Callable[[Path], Any]], needs: str, layout_help: Callable[[Any], str]
) -> tuple[Any, ...]:
    """Each part of a local diffusers-format folder, `loaders[name](folder / name)` in order, offline.

    No folder, a missing one, a missing part or one that fails to load is a ConfigError saying which,
    followed by `layout_help(folder)`; `needs` names what asked for the weights ("backbone=... preset=...").
    """
    root = check_local_parts(folder, list(loaders), needs, layout_help)
    parts = []
    for name, load in loaders.items():
        try:
            parts.append(load(root / name))
        except ConfigError:
            raise
        except Exception as exc:  # OSError, ValueError, safetensors' SafetensorError (a corrupt file), ...
            raise ConfigError(f"cannot load {root / name}: {type(exc).__name__}: {exc}; {layout_help(root)}") from exc
    return tuple(parts)


HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
"""`owner/name`: a Hugging Face hub model id (tried only when no local folder has that path)."""


def fetch_from_hub(repo_id: str, names: Iterable[str]) -> Path:
    """The hub snapshot of `repo_id`'s parts `names` (and model_index.json) in the Hugging Face cache, downloaded
    on first use; offline or unknown is a ConfigError saying how to get a local folder instead."""
    from huggingface_hub import snapshot_download

    patterns = ["model_index.json", *(f"{name}/*" for name in names)]
    try:
        return Path(snapshot_download(repo_id, allow_patterns=patterns))
    except Exception as exc:  # offline, unknown repo, gated model, disk full: the hub's own message says which
        raise ConfigError(f"backbone.pretrained={repo_id} is neither a local folder nor a model the hub gives "
                          f"({type(exc).__name__}: {exc}); download it where the hub is reachable "
                          f"(hf download {repo_id} --local-dir DIR) and set backbone.pretrained=DIR") from exc


def check_local_parts(folder: str | Path | None, names: Iterable[str], needs: str,
                      layout_help: Callable[[Any], str]) -> Path:
    """The folder, when it holds every part `names` as a subfolder; a ConfigError saying what is missing otherwise.

    A value that is no local path but reads `owner/name` is a hub id: its parts are fetched into the
    Hugging Face cache first (`fetch_from_hub`)."""
    if folder is None:
        raise ConfigError(f"{needs} needs weights: {layout_help('PATH')}")
    names = list(names)
    root = Path(folder).expanduser()
    if not root.exists() and HUB_ID.match(str(folder)):
        root = fetch_from_hub(str(folder), names)
    missing = [name + "/" for name in names if not (root / name).is_dir()]
    if not root.is_dir() or missing:
        what = "does not exist" if not root.is_dir() else f"lacks {', '.join(missing)}"
        raise ConfigError(f"weights folder {root} {what}; {layout_help(root)}")
    return root


def load_diffusers_model(cls: type[Model], folder: Path, dtype: torch.dtype) -> Model:
    """`cls.from_pretrained(folder, local_files_only=True)`; without accelerate, config + safetensors by hand.

    diffusers refuses `from_pretrained` for models with `_keep_in_fp32_modules` (e.g. Wan's transformer)
    when accelerate is missing; the fallback builds the model from its config.json, loads every
    `*.safetensors` shard strictly, casts to `dtype` and keeps those modules in float32 as diffusers does.
    """
    if is_accelerate_available():
        return cls.from_pretrained(folder, torch_dtype=dtype, local_files_only=True)
    shards = sorted(folder.glob("*.safetensors"))
    if not (folder / "config.json").is_file() or not shards:
        raise ConfigError(f"{folder} needs config.json and *.safetensors weights (diffusers' save_pretrained layout)")
    model = cls.from_config(cls.load_config(folder, local_files_only=True))
    state: dict[str, torch.Tensor] = {}
    for shard in shards:
        state.update(load_file(shard))
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ConfigError(f"weights in {folder} do not fit {cls.__name__}: missing {result.missing_keys[:5]}, "
                          f"unexpected {result.unexpected_keys[:5]}")
    model.to(dtype)
    keep = set(getattr(cls, "_keep_in_fp32_modules", None) or [])
    for name, module in model.named_modules():
        if keep & set(name.split(".")):
            module.to(torch.float32)
    log.info("loaded %s from %s without accelerate (config + %d safetensors files)", cls.__name__, folder, len(shards))
    return model.eval()


def tiny_tokenizer(corpus: Iterable[str], special_tokens: list[str], template: str, vocab_size: int = 256,
                   **special: str) -> PreTrainedTokenizerFast:
    """A byte-pair tokenizer trained in memory on `corpus` over the printable ASCII alphabet (no file, offline).

    `special_tokens` get the ids 0, 1, ... in order and are never split; `template` is the
    post-processing of one sequence (e.g. "$A </s>" or "<bos> $A"); `special` names the roles
    (pad_token, eos_token, ...) and other tokenizer options such as truncation_side.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

    tokenizer = Tokenizer(models.BPE(unk_token=special.get("unk_token")))
    # newlines are words of their own, so a prompt template's prefix tokenizes the same alone or in full
    newlines = pre_tokenizers.Split("\n", "isolated")
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence([newlines, pre_tokenizers.Metaspace()])
    tokenizer.decoder = decoders.Metaspace()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=special_tokens,
                                  initial_alphabet=[*string.printable, "\u2581"], show_progress=False)
    tokenizer.train_from_iterator(corpus, trainer)
    used = [(token, i) for i, token in enumerate(special_tokens) if token in template.split()]
    tokenizer.post_processor = processors.TemplateProcessing(single=template, special_tokens=used)
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, **special)


_WARNED: set[tuple[str, str]] = set()


def grid_frames(num_frames: int, temporal_stride: int) -> int:
    """The smallest frame count >= num_frames that a causal video VAE takes: temporal_stride * k + 1."""
    if num_frames < 1:
        raise ConfigError(f"data.num_frames must be positive, got {num_frames}")
    return -(-(num_frames - 1) // temporal_stride) * temporal_stride + 1


def pad_to_grid(video: Tensor, temporal_stride: int, size_multiple: tuple[int, int], name: str) -> Tensor:
    """Clips [B, T, 3, H, W] padded to T = temporal_stride*k+1 and H, W to multiples of size_multiple.

    The last frame and the bottom / right edge are repeated (what the VAE sees continues the clip);
    generation crops the decoded video back to the clip's own size (`VideoDiffusionModule.generate`).
    Each padding is reported once, with the data setting that needs none.
    """
    frames, height, width = video.shape[1], video.shape[3], video.shape[4]
    mh, mw = size_multiple
    target = (grid_frames(frames, temporal_stride), -(-height // mh) * mh, -(-width // mw) * mw)
    if target == (frames, height, width):
        return video
    notes = []
    if target[0] != frames:
        notes.append(f"{frames} frames to {target[0]} (last frame repeated; data.num_frames={target[0]} needs none)")
    if target[1:] != (height, width):
        notes.append(f"{height}x{width} to {target[1]}x{target[2]} (edges repeated; data.height={target[1]} "
                     f"data.width={target[2]} need none)")
    for note in notes:
        if (name, note) not in _WARNED:
            _WARNED.add((name, note))
            log.warning("backbone=%s pads clips from %s", name, note)
    b, t, c = video.shape[:3]
    flat = video.reshape(b, t * c, height, width)
    flat = nn.functional.pad(flat, (0, target[2] - width, 0, target[1] - height), mode="replicate")
    video = flat.reshape(b, t, c, target[1], target[2])
    return torch.cat([video, video[:, -1:].expand(-1, target[0] - frames, -1, -1, -1)], dim=1)


DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class DiffusersBackbone(Backbone):
    """What the diffusers adapters share: a trainable `transformer`, frozen VAE and text encoders, a causal VAE.

    Subclasses name themselves (`name`), their presets (`presets`) and their frozen parts (`frozen_parts`,
    attribute names), build the parts in `__init__`, then call `freeze()`.
    """

    name: str = "diffusers"
    presets: tuple[str, ...] = ()
    frozen_parts: tuple[str, ...] = ("vae", "text_encoder")
    tokenizer_parts: tuple[str, ...] = ("tokenizer",)
    condition_latent_frames = 1
    frozen_encoders = True  # the VAE and text encoders never train: video.encoding_cache may store their outputs
    temporal_stride: int = 4

    parts: tuple[str, ...] = ()
    """The subfolders a real preset's weights folder holds (diffusers' layout)."""

    @classmethod
    def layout_help(cls, folder: Any) -> str:
        """What a real preset expects on disk."""
        return f"backbone.pretrained={folder} must be a local diffusers-format folder holding {', '.join(cls.parts)}"

    @classmethod
    def preflight(cls, preset: str | None = None, pretrained: str | None = None, dtype: str = "float32",
                  **params: Any) -> None:
        """The preset and dtype are known, and a real preset's folder holds every part (nothing is loaded)."""
        preset = preset or next(iter(cls.presets))
        cls.weights_dtype(preset, dtype)
        if preset != "tiny":
            check_local_parts(pretrained, cls.parts, f"backbone={cls.name} preset={preset}", cls.layout_help)

    @classmethod
    def weights_dtype(cls, preset: str, dtype: str) -> torch.dtype:
        """The frozen text encoders' dtype, named by backbone.params.dtype; unknown preset or dtype: ConfigError.

        The trainable transformer always keeps float32 master weights (bf16 / fp16 compute comes from the
        trainer's `precision`, autocast): AdamW's updates at lr 2e-5 would round away in bf16 weights.
        """
        if preset not in cls.presets:
            raise ConfigError(f"backbone.preset must be one of {', '.join(cls.presets)}, got {preset!r}")
        if dtype not in DTYPES:
            raise ConfigError(f"backbone.params.dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        return DTYPES[dtype]

    def freeze(self, gradient_checkpointing: bool, dtype: torch.dtype = torch.float32) -> None:
        """Frozen parts: no gradients, eval mode, text encoders in `dtype` (VAEs stay float32, as diffusers keeps
        them); the transformer in float32 (master weights); optionally recompute its blocks in backward."""
        self.transformer.to(torch.float32)
        for name in self.frozen_parts:
            getattr(self, name).requires_grad_(False)
            getattr(self, name).eval()
            if name.startswith("text_encoder"):
                getattr(self, name).to(dtype)
        if gradient_checkpointing:
            self.transformer.enable_gradient_checkpointing()

    def train(self, mode: bool = True) -> DiffusersBackbone:
        """Set training mode on the transformer; the frozen parts stay in eval mode."""
        super().train(mode)
        for name in self.frozen_parts:
            getattr(self, name).eval()
        return self

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """Only the transformer's parameters; the VAE and the text encoders are frozen."""
        return (p for p in self.transformer.parameters() if p.requires_grad)

    def latent_frames(self, num_frames: int) -> int:
        """(T - 1) // 4 + 1 for T padded to 4k+1: a causal video VAE keeps the first frame, compresses the rest."""
        return (grid_frames(num_frames, self.temporal_stride) - 1) // self.temporal_stride + 1

    def export_transformer(self, folder: str | Path) -> Path:
        """Save the (fine-tuned) transformer in diffusers format (safetensors); load it with from_pretrained."""
        folder = Path(folder)
        self.transformer.save_pretrained(folder, safe_serialization=True)
        log.info("exported the %s transformer to %s", self.name, folder)
        return folder

    def export_pretrained(self, folder: str | Path, source: str | Path | None = None) -> Path:
        """A whole diffusers-format folder, loadable as `backbone.pretrained`: the (fine-tuned) transformer,
        and the frozen parts as links into `source` (the folder they came from) or, without one, saved."""
        folder = Path(folder)
        if (folder / "transformer").exists():
            raise ConfigError(f"{folder} already holds an export (transformer/); choose another out=")
        folder.mkdir(parents=True, exist_ok=True)
        self.export_transformer(folder / "transformer")
        for name in (*self.frozen_parts, *self.tokenizer_parts):
            original = Path(source) / name if source else None
            if original is not None and original.is_dir():
                (folder / name).symlink_to(original.resolve(), target_is_directory=True)
            else:
                getattr(self, name).save_pretrained(folder / name)
        return folder
