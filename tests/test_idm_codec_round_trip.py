"""The IDM trained on frames round-tripped through a frozen frame autoencoder (idm.train.codec_round_trip)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

from vidar.backbones.frame_autoencoder import FrameAutoencoder, FrameAutoencoderModule
from vidar.checkpoints import save_weights
from vidar.commands.train import train
from vidar.data.datamodule import FrameDataModule
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.data.augment import plain_dataset
from vidar.idm.codec_round_trip import CodecRoundTrip, RoundTripFrames
from vidar.idm.module import IDMModule
from vidar.idm.resnet import ResNetIDM


def _codec(seed: int = 0) -> FrameAutoencoder:
    torch.manual_seed(seed)
    return FrameAutoencoder(width=4, latent_channels=2).eval()


def _save_codec(path: Path) -> Path:
    codec = _codec()
    save_weights(FrameAutoencoderModule(codec, 1.0, 0, 0.0), path, codec.identity)
    return path


def test_the_round_trip_replaces_the_chosen_share_of_frames_by_their_decoding():
    codec = _codec()
    frames = torch.rand(64, 3, 16, 16) * 2 - 1
    with torch.no_grad():
        decoded = codec.decode(codec.encode(frames)).clamp(-1, 1)
    torch.testing.assert_close(CodecRoundTrip(codec, 1.0)(frames), decoded)

    torch.manual_seed(5)
    chosen = torch.rand(64) < 0.25
    torch.manual_seed(5)
    out = CodecRoundTrip(codec, 0.25)(frames)
    assert 4 < int(chosen.sum()) < 32
    torch.testing.assert_close(out[chosen], decoded[chosen])
    assert torch.equal(out[~chosen], frames[~chosen])  # the others pass untouched

    torch.manual_seed(0)
    noisy = CodecRoundTrip(codec, 1.0, latent_noise=0.5)(frames)
    torch.manual_seed(0)
    noisier = CodecRoundTrip(codec, 1.0, latent_noise=2.0)(frames)
    assert 0 < (noisy - decoded).abs().mean() < (noisier - decoded).abs().mean()
    assert noisier.min() >= -1 and noisier.max() <= 1


def test_the_round_trip_is_configured_or_refused_with_the_fix(tmp_path):
    assert CodecRoundTrip.from_config(None, tmp_path) is None
    assert CodecRoundTrip.from_config({"probability": 0.0, "latent_noise": 0.0, "weights": None}, tmp_path) is None
    with pytest.raises(ConfigError, match=r"unknown keys \['noise'\]"):
        CodecRoundTrip.from_config({"probability": 0.5, "noise": 0.1}, tmp_path)
    with pytest.raises(ConfigError, match=r"autoencoder/weights.safetensors does not exist.*backbone=latent_dit and target=all or target=idm"):
        CodecRoundTrip.from_config({"probability": 0.5, "latent_noise": 0.0, "weights": None}, tmp_path)
    with pytest.raises(ConfigError, match=r"probability=1.5 must be in \(0, 1\]"):
        CodecRoundTrip(_codec(), 1.5)
    with pytest.raises(ConfigError, match="latent_noise=-0.1 must be >= 0"):
        CodecRoundTrip(_codec(), 0.5, -0.1)

    _save_codec(tmp_path / "autoencoder" / "weights.safetensors")  # the run's own autoencoder, found by default
    own = CodecRoundTrip.from_config({"probability": 0.5, "latent_noise": 0.2, "weights": None}, tmp_path)
    assert own.probability == 0.5 and own.latent_noise == 0.2
    assert not any(p.requires_grad for p in own.autoencoder.parameters())
    given = CodecRoundTrip.from_config({"probability": 1.0, "weights": str(tmp_path / "autoencoder" / "weights.safetensors")},
                                       tmp_path / "elsewhere")
    torch.testing.assert_close(given.autoencoder.latent_std, own.autoencoder.latent_std)


class _Recording:
    """A train_frames transform that counts the batches it sees and blanks them."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return torch.zeros_like(frames)


def test_the_idm_module_transforms_training_batches_only_and_saves_no_codec(tmp_path):
    root = tmp_path / "demos"
    ensure_synthetic_dataset(root, episodes=3, num_steps=40, seed=3, height=32, width=32)
    L.seed_everything(0)
    recording = _Recording()
    module = IDMModule(ResNetIDM(depth=18), lr=2e-3, warmup_steps=1, train_frames=recording)
    trainer = L.Trainer(max_steps=3, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, default_root_dir=str(tmp_path),
                        limit_val_batches=1, num_sanity_val_steps=1, check_val_every_n_epoch=1)
    trainer.fit(module, datamodule=FrameDataModule([{"root": str(root)}], 48, 32, batch_size=8))
    assert recording.calls == 3  # one call per training step; the sanity and epoch validations see real frames
    assert "train_frames" not in module.hparams

    with_codec = IDMModule(ResNetIDM(depth=18), train_frames=CodecRoundTrip(_codec(), 1.0))
    assert set(with_codec.state_dict()) == set(IDMModule(ResNetIDM(depth=18)).state_dict())


def test_train_refuses_a_round_trip_without_an_autoencoder_before_collecting(compose_config, tmp_path):
    cfg = compose_config("target=idm", "idm.train.codec_round_trip.probability=0.5", f"data.root={tmp_path / 'demos'}")
    with pytest.raises(ConfigError, match=r"run/autoencoder/weights.safetensors does not exist"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "demos").exists()  # refused before any demonstration was made


class _Frames(torch.utils.data.Dataset):
    """Items with a frame on the uint8 grid (as rendered frames are) and an index."""

    def __init__(self, n: int = 40) -> None:
        g = torch.Generator().manual_seed(1)
        self.frames = torch.randint(0, 256, (n, 3, 16, 16), generator=g).float() / 127.5 - 1
        self.reads = 0

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict:
        self.reads += 1
        return {"frame": self.frames[index], "index": torch.tensor(index)}


def test_the_precomputed_round_trip_stores_each_frame_once_and_draws_it_per_item():
    codec, plain = _codec(), _Frames()
    decoded = CodecRoundTrip(codec, 1.0).decoded(plain.frames)
    wrapped = CodecRoundTrip(codec, 1.0, precompute=True).precomputed(plain, batch_size=16)
    assert plain.reads == 0  # nothing is computed until prepare()
    with pytest.raises(RuntimeError, match=r"prepare\(\) computes the round trips and must run before"):
        wrapped[0]
    wrapped.prepare()
    wrapped.prepare()  # once only
    assert plain.reads == len(plain) and wrapped.frames.dtype == torch.uint8  # one pass, one uint8 copy
    assert len(wrapped) == len(plain) and plain_dataset(wrapped) is plain
    for i in (0, 17, 39):
        item = wrapped[i]
        assert int(item["index"]) == i
        torch.testing.assert_close(item["frame"], decoded[i], atol=1 / 127.5, rtol=0)  # its own frame's round trip

    half = CodecRoundTrip(codec, 0.5, precompute=True).precomputed(plain)
    half.prepare()
    torch.manual_seed(3)
    changed = [not torch.equal(half[i]["frame"], plain.frames[i]) for i in range(len(plain))]
    assert 8 < sum(changed) < 32  # about half of the items, drawn again on every read
    torch.manual_seed(4)
    assert changed != [not torch.equal(half[i]["frame"], plain.frames[i]) for i in range(len(plain))]

    with pytest.raises(ConfigError, match=r"precompute=true stores one round trip per frame.*latent_noise=0 or precompute=false"):
        CodecRoundTrip(codec, 0.5, latent_noise=0.3, precompute=True)


def test_the_datamodule_wraps_training_frames_before_augmentation_and_scores_the_plain_ones(tmp_path):
    root = tmp_path / "demos"
    ensure_synthetic_dataset(root, episodes=3, num_steps=12, seed=3, height=32, width=32)
    blank = CodecRoundTrip(_codec(), 1.0, precompute=True)
    decodings = []

    def black(frames):  # every round trip black, to see where it lands
        decodings.append(len(frames))
        return torch.full_like(frames, -1.0)

    blank.decoded = black
    data = FrameDataModule([{"root": str(root)}], 48, 32, batch_size=4, val_episodes=1, train_wrapper=blank.precomputed,
                           augment={"color_jitter": 0.3})
    data.setup("fit")
    train_set = data.train_sets[0]
    assert isinstance(train_set.dataset, RoundTripFrames)  # the round trip, inside the augmentation
    assert data.split_datasets()["train"][0]["frame"].std() > 0 and not decodings  # scoring the splits computes none
    loader = data.train_dataloader()
    assert sum(decodings) == len(train_set)  # the loader prepares every frame's round trip, once
    data.train_dataloader()
    assert sum(decodings) == len(train_set)
    frame = next(iter(loader))["frame"][0]
    assert frame.min() == -1 and frame.max() == -1  # jitter keeps black black: the round trip came first
    plain = data.split_datasets()["train"]
    assert not isinstance(plain, RoundTripFrames) and plain[0]["frame"].std() > 0
    assert data.train_actions().shape[0] == len(train_set)
    assert data.val_set[0]["frame"].std() > 0  # validation reads rendered frames


def test_the_round_trip_bench_times_both_ways_at_tiny_size():
    from conftest import load_bench

    bench = load_bench("bench_idm_train")
    rows = bench.round_trip_rows(16, 16, batch=2, frames=4, steps=1, warmup=0)
    assert [row.split(" | ")[0] for row in rows] == ["| rendered frames", "| round trip on every batch",
                                                    "| round trip precomputed"]
    assert rows[0].split(" | ")[2] == "1.00x" and "once for 4 frames" in rows[2]
