"""AlohaSim snapshots and `try_branches`: a rollout continues bit for bit, and each branch reports what it reached."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from vidar.sim import AlohaSim  # noqa: E402
from vidar.sim.branching import try_branches  # noqa: E402
from vidar.sim.experts import expert_joint_trajectory  # noqa: E402

H, W = 48, 64
SEED = 2


@pytest.fixture(scope="module")
def expert():
    return expert_joint_trajectory("transfer_cube", SEED)


@pytest.fixture
def sim():
    env = AlohaSim("transfer_cube", height=H, width=W)
    yield env
    env.close()


def rollout(env, actions):
    """qpos after each step, the rewards, and the env's counters at the end."""
    states, rewards = [], []
    for action in actions:
        states.append(env.step(action, render=False).qpos)
        rewards.append(env.reward)
    return np.stack(states), rewards, (env.steps, env.max_reward_reached, env.clipped_steps)


def test_restore_continues_a_rollout_bit_for_bit(sim, expert):
    sim.reset(SEED, render=False)
    rollout(sim, expert[:120])
    snap = sim.snapshot()
    beyond = expert[120:180] + 0.05  # off the expert's path, some gripper commands past their limits
    first = rollout(sim, beyond)
    sim.restore(snap)
    assert sim.steps == 120
    second = rollout(sim, beyond)
    np.testing.assert_array_equal(first[0], second[0])
    assert first[1:] == second[1:]
    assert first[2][2] > 0  # the clipping counter came back with the snapshot and counted again alike


def test_restore_refuses_a_snapshot_of_another_episode(sim):
    sim.reset(SEED, render=False)
    snap = sim.snapshot()
    sim.reset(SEED + 1, render=False)
    with pytest.raises(ValueError, match=f"seed {SEED}"):
        sim.restore(snap)
    with pytest.raises(RuntimeError, match="reset"):
        AlohaSim("transfer_cube", height=H, width=W).snapshot()


def test_branches_report_what_each_chunk_reaches_and_leave_the_rollout_as_it_was(sim, expert):
    sim.reset(SEED, render=False)
    rollout(sim, expert[:150])  # this seed's expert grasps at step 162 and hands over at step 242
    reference = AlohaSim("transfer_cube", height=H, width=W)
    reference.reset(SEED, render=False)
    rollout(reference, expert[:150])
    hold = np.repeat(expert[149:150], 250, axis=0)
    branches = try_branches(sim, [hold, expert[150:400], expert[150:200]], render_end=True)
    held, finished, partial = branches
    assert finished.success and finished.episode_best == 4 and finished.chunk_best == 4
    assert held.chunk_best == held.episode_best == 0 and not held.success and held.steps == 250
    assert partial.steps == 50 and partial.chunk_best == partial.reward == 2 and not partial.success
    assert finished.images["top"].shape == (H, W, 3)
    assert not np.array_equal(held.images["top"], finished.images["top"])
    # the rollout goes on from where it was, exactly as one that tried nothing
    after = rollout(sim, expert[150:400])
    expected = rollout(reference, expert[150:400])
    np.testing.assert_array_equal(after[0], expected[0])
    assert after[1:] == expected[1:] and sim.success
    reference.close()


def test_a_branch_stops_at_the_episodes_step_limit(expert):
    env = AlohaSim("transfer_cube", height=H, width=W, max_steps=50)
    env.reset(SEED, render=False)
    rollout(env, expert[:40])
    (branch,) = try_branches(env, [expert[40:100]])
    assert branch.steps == 10 and branch.images is None
    assert env.steps == 40
    env.close()
