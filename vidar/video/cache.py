"""A disk cache of what the frozen parts of a backbone compute: VAE latents of clips, text embeddings of prompts.

The real backbones (wan22, hunyuan) keep their VAE and text encoders frozen, so a clip's latents and a
prompt's embeddings never change during fine-tuning; computing them once saves most of a step's
encoder time. Every entry is keyed by a hash of

- the backbone: its Hydra node (name and params) plus, when it loads weights from a folder, each
  file's name, size and modification time there, and
- the data: for a clip, its episode file (path, size, modification time), the frame indices and the
  aggregated frame size and layout (`clip_key` of `ClipDataset` items); for text, the prompt itself,

so another model, another preset, changed weights or a re-collected episode can never hit a stale
entry. Each file also records the backbone key it was made with, and is checked on reading. Entries
are safetensors files written atomically (temp file, then rename), so ranks and interrupted runs
never leave half a file. A missing or unreadable entry is recomputed and rewritten.

Under sharded training (FSDP, ZeRO-3) the encoders' blocks are shards every rank must gather together,
but ranks miss different entries; `agree` makes every rank call the encoder as often as the rank that
misses most (the extra calls are thrown away).

Layout: `<dir>/<backbone key>/{backbone.json, latents/<key>.safetensors, text/<key>.safetensors}`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import Tensor

from vidar.atomic import atomic_path, write_text
from vidar.backbones.base import Backbone, TextCondition

log = logging.getLogger(__name__)


def _digest(*parts: str) -> str:
    return hashlib.sha256("\x1f".join(parts).encode()).hexdigest()


def weights_fingerprint(folder: str | os.PathLike | None) -> list[list[Any]]:
    """(relative path, size, mtime_ns) of every file under a weights folder, or of a weights file (latent_dit's
    autoencoder); [] without one."""
    if not folder:
        return []
    root = Path(folder).expanduser()
    if root.is_file():
        return [[root.name, root.stat().st_size, root.stat().st_mtime_ns]]
    if not root.is_dir():
        return []
    return [[str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns]
            for p in sorted(root.rglob("*")) if p.is_file()]


def backbone_key(node: Mapping[str, Any]) -> str:
    """The hash of a backbone's Hydra node ({name, params}) and of its weights folder's files."""
    params = dict(node.get("params") or {})
    identity = {"name": str(node.get("name")), "params": params,
                "weights": weights_fingerprint(params.get("pretrained"))}
    return _digest(json.dumps(identity, sort_keys=True, default=str))


Agree = Callable[[int], int]  # a rank's number of encoder calls -> the most any rank makes


class EncodingCache:
    """Latents and text embeddings of one backbone (identified by `key`, see `backbone_key`) under `folder`."""

    def __init__(self, folder: str | os.PathLike, key: str, identity: Mapping[str, Any] | None = None) -> None:
        self.key = key
        self.root = Path(folder).expanduser() / key[:24]
        (self.root / "latents").mkdir(parents=True, exist_ok=True)
        (self.root / "text").mkdir(parents=True, exist_ok=True)
        about = self.root / "backbone.json"
        if identity is not None and not about.is_file():
            write_text(about, json.dumps({"key": key, **dict(identity)}, indent=2, default=str))
        self._text: dict[str, TextCondition] = {}
        self.hits = self.misses = 0

    # --- latents --------------------------------------------------------------------------------

    def latents(self, backbone: Backbone, video: Tensor, clip_keys: Sequence[str],
                agree: Agree | None = None) -> Tensor:
        """backbone.encode(video) [B, C, T', h, w], reading cached clips and encoding (then storing) the rest.

        `agree(n)` is the most encoder calls any rank makes (sharded training, see the module docstring):
        a rank that needs fewer makes the rest on a throwaway clip, so every rank joins each gather.
        """
        if len(clip_keys) != video.shape[0]:
            raise ValueError(f"{len(clip_keys)} clip keys for a batch of {video.shape[0]} clips")
        paths = [self.root / "latents" / f"{_digest(self.key, k, str(tuple(video.shape[1:])))}.safetensors"
                 for k in clip_keys]
        found = [self._read(p, "latents") for p in paths]
        todo = [i for i, t in enumerate(found) if t is None]
        self.hits += len(paths) - len(todo)
        self.misses += len(todo)
        calls = agree(int(bool(todo))) if agree is not None else int(bool(todo))
        if todo:
            fresh = backbone.encode(video[todo])
            for i, latent in zip(todo, fresh):
                self._write(paths[i], {"latents": latent})
                found[i] = latent
        elif calls:
            backbone.encode(video[:1])  # keeps step with a rank that missed
        return torch.stack([t.to(device=video.device, dtype=video.dtype) for t in found])

    # --- text ------------------------------------------------------------------------------------

    def text(self, backbone: Backbone, prompts: Sequence[str], agree: Agree | None = None) -> TextCondition:
        """backbone.encode_text(prompts), each prompt's embedding read from memory or disk when known.

        `agree` as for `latents`: ranks with fewer unknown prompts encode the empty prompt until they have
        made as many encoder calls as the rank with the most.
        """
        device = next(backbone.parameters()).device
        unknown = [p for p in dict.fromkeys(prompts) if p not in self._text]
        paths = {p: self.root / "text" / f"{_digest(self.key, p)}.safetensors" for p in unknown}
        stored = {p: self._read(paths[p], None) for p in unknown}
        missing = [p for p in unknown if stored[p] is None]
        calls = agree(len(missing)) if agree is not None else len(missing)
        for prompt in missing:
            condition = backbone.encode_text([prompt])
            stored[prompt] = {"tokens": condition.tokens[0], "mask": condition.mask[0]}
            if condition.pooled is not None:
                stored[prompt]["pooled"] = condition.pooled[0]
            self._write(paths[prompt], stored[prompt])
        for _ in range(calls - len(missing)):
            backbone.encode_text([""])  # keeps step with a rank that has more prompts to encode
        self.misses += len(missing)
        self.hits += len(unknown) - len(missing)
        for prompt in unknown:
            tensors = stored[prompt]
            self._text[prompt] = TextCondition(tensors["tokens"][None].cpu(), tensors["mask"][None].cpu(),
                                               tensors["pooled"][None].cpu() if "pooled" in tensors else None)
        merged = self._text[prompts[0]]
        for prompt in prompts[1:]:
            merged = TextCondition.cat(merged, self._text[prompt])
        return TextCondition(merged.tokens.to(device), merged.mask.to(device),
                             None if merged.pooled is None else merged.pooled.to(device))

    # --- files ----------------------------------------------------------------------------------

    def _read(self, path: Path, only: str | None) -> Tensor | dict[str, Tensor] | None:
        """The tensors of an entry, or None when it is missing, unreadable or made with another backbone."""
        if not path.is_file():
            return None
        try:
            with safe_open(path, framework="pt") as f:
                if (f.metadata() or {}).get("backbone") != self.key:
                    log.warning("%s was made with another backbone; recomputing it", path)
                    return None
                tensors = {name: f.get_tensor(name) for name in f.keys()}
        except (OSError, ValueError, SafetensorError) as exc:
            log.warning("cache entry %s is unreadable (%s); recomputing it", path, exc)
            return None
        return tensors[only] if only else tensors

    def _write(self, path: Path, tensors: dict[str, Tensor]) -> None:
        with atomic_path(path) as tmp:
            save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp),
                      metadata={"backbone": self.key})
