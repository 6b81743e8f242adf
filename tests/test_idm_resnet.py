"""ResNetIDM: overfits a fixed batch to the paper's criterion, loads local weights, refuses bad config."""

from __future__ import annotations

from pathlib import Path

import pytest
import timm
import torch
from conftest import overfit_idm, random_frames_and_actions
from omegaconf import OmegaConf
from safetensors.torch import save_file

from vidar.errors import ConfigError, DataError
from vidar.idm.base import IDMOutput, InverseDynamics
from vidar.idm.resnet import ResNetIDM

CONF = Path(__file__).resolve().parents[1] / "conf" / "idm" / "resnet.yaml"


def _batch(n: int = 8, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    return random_frames_and_actions(n, seed)


def test_overfits_eight_frames_to_full_accuracy() -> None:
    torch.manual_seed(0)
    frames, actions = _batch()
    accuracy, step, terms = overfit_idm(ResNetIDM(depth=18), frames, actions, lr=2e-3)
    assert accuracy == 1.0, f"accuracy {accuracy} after {step} steps"
    assert set(terms) == {"huber"}


def test_output_contract_and_predict_restores_mode() -> None:
    model = ResNetIDM(depth=18, action_dim=14)
    frames, actions = _batch(n=2)
    model.normalizer.fit(actions)
    assert isinstance(model, InverseDynamics)
    out = model(frames)
    assert isinstance(out, IDMOutput) and out.actions.shape == (2, 14) and out.aux == {}
    wide = model(torch.zeros(1, 3, 72, 64)).actions
    assert wide.shape == (1, 14)
    model.train()
    pred = model.predict(frames)
    assert model.training and not pred.requires_grad
    model.eval()
    torch.testing.assert_close(pred, model.normalizer.denormalize(model(frames).actions))
    with pytest.raises(DataError, match=r"\[B,3,H,W\]"):
        model(torch.zeros(2, 48, 32, 3))


def test_bf16_predict_stays_close_to_float32_and_returns_float32() -> None:
    frames, actions = _batch(n=4)  # 48x32 frames: ResNet's last stage gives a 2x1 map
    for seed in range(4):
        torch.manual_seed(seed)
        model = ResNetIDM(depth=18, action_dim=14)
        model.normalizer.fit(actions)
        full, half = model.predict(frames), model.predict(frames, precision="bf16")
        assert half.dtype == torch.float32 and not torch.equal(full, half)  # really computed in bf16
        assert ((half - full).abs() / model.normalizer.std).max() < 0.05  # a few bf16 ulps of the z-scores
    with pytest.raises(ConfigError, match="precision"):
        model.predict(frames, precision="fp8")


class _ThinStridedConvIDM(InverseDynamics):
    """The layer shape that oneDNN's bf16 convolution gets wrong: stride 2 onto a 1-pixel-wide output."""

    def __init__(self, action_dim: int = 14) -> None:
        super().__init__(action_dim)
        self.lift = torch.nn.Conv2d(3, 256, 1)
        self.down = torch.nn.Conv2d(256, 512, 3, stride=2, padding=1)
        self.head = torch.nn.Linear(512, action_dim)

    def forward(self, frames: torch.Tensor) -> IDMOutput:
        return IDMOutput(self.head(self.down(self.lift(frames)).mean((2, 3))))


def test_bf16_predict_survives_the_onednn_thin_strided_convolution_bug() -> None:
    frames = torch.rand(4, 3, 3, 2) * 2 - 1  # -> a 2x1 output of the strided layer
    for seed in range(20):  # unguarded, most of these calls come out wrong
        torch.manual_seed(seed)
        model = _ThinStridedConvIDM()
        model.normalizer.fit(torch.randn(16, 14))
        full, half = model.predict(frames), model.predict(frames, precision="bf16")
        assert torch.isfinite(half).all() and ((half - full).abs() / model.normalizer.std).max() < 0.05, seed


def test_predict_refuses_an_unfitted_normalizer() -> None:
    with pytest.raises(ConfigError, match="not fitted"):
        ResNetIDM(depth=18).predict(torch.zeros(1, 3, 48, 32))


def test_missing_weights_file_is_a_config_error(tmp_path: Path) -> None:
    missing = tmp_path / "resnet18.safetensors"
    with pytest.raises(ConfigError, match="resnet18.safetensors"):
        ResNetIDM(depth=18, weights=str(missing))


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_local_weights_load_into_the_backbone(tmp_path: Path, suffix: str) -> None:
    torch.manual_seed(1)
    source = timm.create_model("resnet18", pretrained=False, num_classes=1000)
    state = {k: v.contiguous() for k, v in source.state_dict().items()}
    path = tmp_path / f"resnet18{suffix}"
    if suffix == ".safetensors":
        save_file(state, str(path))
    else:
        torch.save(state, path)
    model = ResNetIDM(depth=18, weights=str(path))
    torch.testing.assert_close(model.backbone.conv1.weight, source.conv1.weight)
    torch.testing.assert_close(model.backbone.layer4[1].bn2.running_var, source.layer4[1].bn2.running_var)
    assert model.backbone.fc.weight.shape == (14, 512)


def test_weights_of_another_depth_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "resnet34.safetensors"
    save_file(timm.create_model("resnet34", pretrained=False).state_dict(), str(path))
    with pytest.raises(ConfigError, match="does not fit timm's resnet18"):
        ResNetIDM(depth=18, weights=str(path))


def test_unknown_depth_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="depth=19"):
        ResNetIDM(depth=19)


def test_builds_from_the_shipped_hydra_params_with_the_target_embodiments_action_size() -> None:
    from vidar import builders

    node = OmegaConf.load(CONF)
    assert node.params.action_dim is None  # the target's, filled in by `train` (or for an embodiment)
    with pytest.raises(ConfigError, match="action_dim must be a positive integer, got None"):
        ResNetIDM(**OmegaConf.to_container(node.params))
    model = builders.build_idm(node, "aloha")
    assert model.action_dim == 14 and model.normalizer.action_dim == 14
