"""The bc baseline: action chunks from the demonstrations, its stage in `train`, and the policy it makes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vidar.commands.train import train
from vidar.data.clips import FrameDataset
from vidar.data.synthetic import ensure_synthetic_dataset
from vidar.errors import ConfigError
from vidar.policies import EpisodeContext, build_policy
from vidar.policies.bc import BCPolicy
from vidar.protocol import Observation


def test_items_carry_the_chunk_of_actions_that_follows_them(tmp_path):
    ensure_synthetic_dataset(tmp_path, episodes=1, num_steps=12)
    dataset = FrameDataset(sorted(tmp_path.glob("*.hdf5")), height=24, width=16, action_chunk=5)
    actions = dataset.store.episodes[0].actions()
    first, last = dataset[0], dataset[10]
    np.testing.assert_array_equal(first["actions"].numpy(), actions[0:5])
    assert first["actions_valid"].all() and last["actions_valid"].tolist() == [True, True, False, False, False]
    np.testing.assert_array_equal(last["actions"].numpy(), actions[[10, 11, 11, 11, 11]])  # the last one held


def test_train_target_bc_learns_the_chunks_and_the_policy_acts_at_the_control_rate(compose_config, tmp_path):
    overrides = ["target=bc", "trainer.max_steps=-1", "bc.max_steps=60", "bc.chunk=4", "bc.dim=32", "bc.heads=2",
                 "bc.layers=1", "bc.width=8", "bc.batch_size=8", "bc.augment=null", "bc.warmup_steps=5", "bc.lr=2e-3",
                 f"data.root={tmp_path / 'demos'}"]
    summary = train(compose_config(*overrides), tmp_path / "run")
    assert summary["bc"]["global_step"] == 60 and "idm" not in summary and "video" not in summary
    rows = (tmp_path / "run" / "bc" / "version_0" / "metrics.csv").read_text().splitlines()
    column = rows[0].split(",").index("bc/train_l1")
    losses = [float(r.split(",")[column]) for r in rows[1:] if r.split(",")[column]]
    assert losses[-1] < 0.8 * losses[0]  # training reduces the loss

    policy = build_policy({"name": "bc", "run": str(tmp_path / "run"), "device": "cpu"})
    assert isinstance(policy, BCPolicy) and policy.fps == 50.0  # the synthetic demonstrations' stored rate
    policy.reset(EpisodeContext("transfer_cube", 0))
    views = {name: np.zeros((24, 32, 3), np.uint8) for name in ("top", "left_wrist", "right_wrist")}
    chunk = policy.act(Observation(np.zeros(14, np.float32), np.zeros(14, np.float32), views), "move")
    assert chunk.shape == (2, 14) and np.isfinite(chunk).all()  # half of the 4 rows' 4 steps at 50 Hz
    with pytest.raises(ConfigError, match="policy.execute_steps must be between 1 and the chunk's 4"):
        build_policy({"name": "bc", "run": str(tmp_path / "run"), "execute_steps": 9})
    (tmp_path / "no_bc").mkdir()
    for name in ("config.yaml", "embodiment.json"):  # a run that trained something else
        (tmp_path / "no_bc" / name).write_bytes((tmp_path / "run" / name).read_bytes())
    with pytest.raises(ConfigError, match="train one with `python -m vidar train target=bc"):
        build_policy({"name": "bc", "run": str(tmp_path / "no_bc")})
    assert torch.is_tensor(policy.model.action_norm.mean) and policy.model.action_norm.is_fitted


def test_the_training_evaluation_judges_the_bc_module_as_its_policy():
    from omegaconf import OmegaConf

    from vidar.callbacks.aloha_eval import RunPolicyFactory
    from vidar.policies.bc.model import ActionChunker, ActionChunkerModule

    data = OmegaConf.create({"height": 24, "width": 32, "embodiment": "auto"})
    module = ActionChunkerModule(ActionChunker(14, 14, fps=10.0, chunk=4, dim=16, heads=2, layers=1, width=4),
                                 lr=1e-3, warmup_steps=0, weight_decay=0.0)
    policy = RunPolicyFactory(data, policy={})(module)
    assert isinstance(policy, BCPolicy) and policy.model is module.model and policy.execute_steps == 8
