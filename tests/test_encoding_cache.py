"""The latent / text-embedding cache of the frozen encoders: keyed by backbone and data, never stale."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from vidar.backbones.wan22 import Wan22Backbone
from vidar.data.clips import ClipDataset
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.video.cache import EncodingCache, backbone_key
from vidar.video.module import VideoDiffusionModule

NODE = {"name": "wan22", "params": {"preset": "tiny", "pretrained": None}}


@pytest.fixture(scope="module")
def tiny() -> Wan22Backbone:
    torch.manual_seed(0)
    return Wan22Backbone(preset="tiny")


class Counting:
    """Counts the clips and prompts that really went through the encoders."""

    def __init__(self, backbone: Wan22Backbone, monkeypatch: pytest.MonkeyPatch) -> None:
        self.clips = self.prompts = 0
        encode, encode_text = backbone.encode, backbone.encode_text

        def counted_encode(video):
            self.clips += video.shape[0]
            return encode(video)

        def counted_text(prompts):
            self.prompts += len(prompts)
            return encode_text(prompts)

        monkeypatch.setattr(backbone, "encode", counted_encode)
        monkeypatch.setattr(backbone, "encode_text", counted_text)


def clips(root: Path) -> ClipDataset:
    files = ensure_synthetic_dataset(root, episodes=2, num_steps=12, seed=3, height=24, width=32)
    return ClipDataset(files, num_frames=5, fps=50, height=96, width=32, random_start=False, samples_per_episode=2)


def batch_of(dataset: ClipDataset) -> dict:
    items = [dataset[i] for i in range(len(dataset))]
    return {"video": torch.stack([i["video"] for i in items]), "prompt": [i["prompt"] for i in items],
            "clip_key": [i["clip_key"] for i in items]}


def test_second_pass_reads_every_latent_and_prompt_from_disk(tiny, tmp_path, monkeypatch) -> None:
    batch = batch_of(clips(tmp_path / "data"))
    counter = Counting(tiny, monkeypatch)
    module = VideoDiffusionModule(tiny, encoding_cache=EncodingCache(tmp_path / "cache", backbone_key(NODE), NODE))
    torch.manual_seed(1)
    first = module.flow_loss(batch["video"], batch["prompt"], clip_keys=batch["clip_key"])
    assert counter.clips == 4 and counter.prompts == 1  # one distinct prompt
    # a fresh cache object (a new run) over the same folder encodes nothing and gives the same loss
    module.encoding_cache = EncodingCache(tmp_path / "cache", backbone_key(NODE), NODE)
    torch.manual_seed(1)
    second = module.flow_loss(batch["video"], batch["prompt"], clip_keys=batch["clip_key"])
    assert counter.clips == 4 and counter.prompts == 1 and module.encoding_cache.hits == 5
    torch.testing.assert_close(first, second)
    cached = module.encoding_cache.latents(tiny, batch["video"], batch["clip_key"])
    torch.testing.assert_close(cached, tiny.encode(batch["video"]))


def test_the_key_changes_with_the_config_the_weights_and_the_data(tmp_path) -> None:
    base = backbone_key(NODE)
    assert backbone_key({**NODE, "params": {**NODE["params"], "max_text_tokens": 32}}) != base
    assert backbone_key({"name": "hunyuan", "params": NODE["params"]}) != base
    weights = tmp_path / "weights"
    (weights / "vae").mkdir(parents=True)
    (weights / "vae" / "diffusion_pytorch_model.safetensors").write_bytes(b"x" * 10)
    real = {"name": "wan22", "params": {"preset": "ti2v_5b", "pretrained": str(weights)}}
    before = backbone_key(real)
    (weights / "vae" / "diffusion_pytorch_model.safetensors").write_bytes(b"y" * 11)  # weights replaced
    assert backbone_key(real) != before
    # a re-collected episode changes its clips' keys
    dataset = clips(tmp_path / "data")
    key = dataset[0]["clip_key"]
    path = dataset.store.episodes[0].path
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 1_000_000))
    assert clips(tmp_path / "data")[0]["clip_key"] != key
    assert dataset[1]["clip_key"] != key  # another start in the same file


def test_entries_of_another_backbone_or_corrupt_files_are_recomputed(tiny, tmp_path, monkeypatch) -> None:
    batch = batch_of(clips(tmp_path / "data"))
    cache = EncodingCache(tmp_path / "cache", backbone_key(NODE), NODE)
    cache.latents(tiny, batch["video"][:2], batch["clip_key"][:2])
    entries = sorted((cache.root / "latents").glob("*.safetensors"))
    assert len(entries) == 2
    save_file({"latents": torch.zeros(48, 2, 6, 2)}, entries[0], metadata={"backbone": "another model"})
    entries[1].write_bytes(b"corrupt")
    counter = Counting(tiny, monkeypatch)
    again = cache.latents(tiny, batch["video"][:2], batch["clip_key"][:2])
    assert counter.clips == 2
    torch.testing.assert_close(again, tiny.encode(batch["video"][:2]))
    assert len(list((cache.root / "latents").glob("*.tmp"))) == 0


def test_auto_turns_the_cache_on_for_frozen_encoders_only(compose_config, tmp_path) -> None:
    from vidar import builders
    from vidar.stages.video import encoding_cache
    from vidar.training.settings import TrainSettings

    cfg = compose_config(f"video.encoding_cache_dir={tmp_path}")
    assert encoding_cache(TrainSettings.from_config(cfg), builders.build_backbone(cfg.backbone)) is None  # pixels
    cfg = compose_config("backbone=wan22", "backbone.preset=tiny", f"video.encoding_cache_dir={tmp_path}",
                         tiny=False)
    cache = encoding_cache(TrainSettings.from_config(cfg), Wan22Backbone(preset="tiny"))
    assert isinstance(cache, EncodingCache) and (cache.root / "backbone.json").is_file()
