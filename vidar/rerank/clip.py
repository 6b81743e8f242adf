"""`clip`: agreement of the imagined video with the instruction, by transformers' CLIPModel from a local folder.

Score = mean cosine similarity between the instruction's text embedding and the image embeddings of
`frames` uniformly sampled generated frames (the observation itself is left out). Weights load only
from `reranker.pretrained=DIR` (a `save_pretrained` folder: config.json, the weights, the tokenizer
files); nothing is downloaded.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from vidar.errors import ConfigError
from vidar.rerank.base import Candidates, Ranking, Reranker

# CLIP's own image normalisation (OpenAI's), used when the folder has no preprocessor_config.json
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def embeddings(output) -> Tensor:
    """A features call's tensor: transformers 5 returns a model output whose pooler_output is the projection."""
    if isinstance(output, Tensor):
        return output
    for name in ("image_embeds", "text_embeds", "pooler_output"):
        value = getattr(output, name, None)
        if isinstance(value, Tensor):
            return value
    raise TypeError(f"cannot find the embeddings in a {type(output).__name__}")


def uniform_frames(length: int, count: int, skip_first: bool = True) -> list[int]:
    """`count` frame indices spread evenly over a clip, the conditioning frame 0 left out when others exist."""
    first = 1 if skip_first and length > 1 else 0
    count = max(1, min(int(count), length - first))
    return torch.linspace(first, length - 1, count).round().long().tolist()


class ClipReranker(Reranker):
    """Mean image-text similarity of sampled frames with the instruction (higher is better)."""

    def __init__(self, pretrained: str | None = None, frames: int = 6, device: str = "auto",
                 template: str = "{instruction}") -> None:
        from transformers import AutoTokenizer, CLIPModel

        if not pretrained:
            raise ConfigError("reranker=clip needs reranker.pretrained=DIR, a local folder of a transformers CLIPModel "
                              "(config.json, model.safetensors, tokenizer files), e.g. one saved from "
                              "openai/clip-vit-base-patch32 with save_pretrained")
        folder = Path(str(pretrained)).expanduser()
        if not (folder / "config.json").is_file():
            raise ConfigError(f"reranker.pretrained={folder} has no config.json; give the folder a CLIPModel was "
                              "saved to (save_pretrained), with its tokenizer saved beside it")
        try:
            self.model = CLIPModel.from_pretrained(folder, local_files_only=True).eval()
            self.tokenizer = AutoTokenizer.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"reranker.pretrained={folder}: cannot load a CLIPModel and its tokenizer "
                              f"({exc})") from exc
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.model.to(device)
        self.frames, self.template = int(frames), template
        self.size = int(self.model.config.vision_config.image_size)
        self.mean, self.std = _normalisation(folder)

    @torch.no_grad()
    def rank(self, candidates: Candidates) -> Ranking:
        videos = candidates.videos
        k = len(videos)
        index = uniform_frames(videos.shape[1], self.frames)
        device = next(self.model.parameters()).device
        images = videos[:, index].flatten(0, 1).float().to(device)
        images = F.interpolate((images + 1) / 2, size=(self.size, self.size), mode="bilinear", antialias=True,
                               align_corners=False)
        mean, std = (torch.tensor(v, device=device).view(1, 3, 1, 1) for v in (self.mean, self.std))
        image = embeddings(self.model.get_image_features(pixel_values=(images - mean) / std))
        tokens = self.tokenizer([self.template.format(instruction=candidates.instruction)], padding=True,
                                truncation=True, return_tensors="pt").to(device)
        text = embeddings(self.model.get_text_features(**tokens))
        similarity = (F.normalize(image, dim=-1) @ F.normalize(text, dim=-1).T).view(k, len(index)).float().cpu()
        scores = similarity.mean(dim=1)
        details = [{"similarity": round(float(scores[i]), 6), "min_similarity": round(float(similarity[i].min()), 6),
                    "score": round(float(scores[i]), 6)} for i in range(k)]
        return Ranking(scores, details)


def _normalisation(folder: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The image mean / std of the folder's preprocessor_config.json, else CLIP's."""
    config = folder / "preprocessor_config.json"
    if config.is_file():
        values = json.loads(config.read_text())
        if values.get("image_mean") and values.get("image_std"):
            return tuple(values["image_mean"]), tuple(values["image_std"])
    return CLIP_MEAN, CLIP_STD
