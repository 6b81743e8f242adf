"""The rectified-flow maths of vidar/video/flow.py."""

import math

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler

from vidar.errors import ConfigError
from vidar.backbones import diffusers_time
from vidar.video import flow


def test_oracle_velocity_sampling_lands_on_the_target():
    target = torch.randn(3, 4, 5, 6)
    noise = flow.seeded_noise(target.shape, seeds=[1, 2])

    def oracle(x, t):  # the straight-line velocity towards the known target
        return (target - x) / (1 - flow._broadcast(t, x))

    sample = flow.euler_sample(oracle, noise, steps=7, shift=3.0)
    torch.testing.assert_close(sample, target.expand_as(sample), atol=1e-5, rtol=1e-5)


def test_exact_velocity_gives_zero_loss_and_a_wrong_one_does_not():
    data, noise = torch.randn(2, 3, 4, 8, 8), torch.randn(2, 3, 4, 8, 8)
    assert flow.flow_loss(data - noise, noise, data).item() == 0.0
    assert flow.flow_loss(torch.zeros_like(data), noise, data).item() > 0.5


def test_loss_mask_leaves_conditioning_frames_out():
    data, noise = torch.randn(1, 3, 4, 2, 2), torch.randn(1, 3, 4, 2, 2)
    predicted = data - noise
    predicted[:, :, 0] += 100.0  # wrong only on frame 0
    mask = torch.tensor([False, True, True, True])[None, None, :, None, None]
    assert flow.flow_loss(predicted, noise, data, mask).item() == 0.0
    assert flow.flow_loss(predicted, noise, data).item() > 1.0


def test_interpolation_endpoints_follow_the_papers_convention():
    data, noise = torch.randn(2, 3), torch.randn(2, 3)
    torch.testing.assert_close(flow.interpolate(noise, data, torch.zeros(2)), noise)  # t = 0 is noise
    torch.testing.assert_close(flow.interpolate(noise, data, torch.ones(2)), data)  # t = 1 is data


def test_per_frame_times_broadcast_over_video_latents():
    data, noise = torch.randn(2, 3, 4, 5, 5), torch.randn(2, 3, 4, 5, 5)
    t = torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    x = flow.interpolate(noise, data, t)
    torch.testing.assert_close(x[0, :, 0], data[0, :, 0])
    torch.testing.assert_close(x[0, :, 1], noise[0, :, 1])
    torch.testing.assert_close(x[1, :, 1], data[1, :, 1])


def test_shift_moves_times_towards_noise_and_one_is_identity():
    t = torch.linspace(0.05, 0.95, 19)
    torch.testing.assert_close(flow.shift_time(t, 1.0), t)
    assert (flow.shift_time(t, 5.0) < t).all()
    grid = flow.time_grid(10, shift=5.0)
    assert grid[0] == 0 and grid[-1] == 1 and (grid.diff() > 0).all()


def test_timestep_samplers_have_the_documented_distributions():
    g = torch.Generator().manual_seed(0)
    uniform = flow.sample_timesteps(20000, "uniform", generator=g)
    logit = flow.sample_timesteps(20000, "logit_normal", generator=g)
    shifted = flow.sample_timesteps(20000, "logit_normal", shift=7.0, generator=g)
    assert abs(uniform.mean().item() - 0.5) < 0.01 and abs(uniform.std().item() - 12 ** -0.5) < 0.01
    assert abs(logit.median().item() - 0.5) < 0.01 and logit.std().item() < uniform.std().item()
    assert shifted.median().item() < 0.2  # shift 7 (the authors' HunyuanVideo value) favours noisy times
    with pytest.raises(ConfigError, match="timestep sampler"):
        flow.sample_timesteps(4, "cosine")


def test_k_seeds_in_one_batch_match_each_seed_alone():
    batch = flow.seeded_noise((3, 4), seeds=[5, 6, 7])
    for i, seed in enumerate([5, 6, 7]):
        torch.testing.assert_close(batch[i], flow.seeded_noise((3, 4), seeds=[seed])[0])
    assert not torch.equal(batch[0], batch[1])


def test_one_euler_step_equals_diffusers_flow_match_scheduler_step():
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=1.0)
    scheduler.set_timesteps(10)
    sample, model_output = torch.randn(1, 4, 2, 8, 8), torch.randn(1, 4, 2, 8, 8)  # model_output: noise - data
    i = 3
    sigma, sigma_next = scheduler.sigmas[i], scheduler.sigmas[i + 1]
    theirs = scheduler.step(model_output, scheduler.timesteps[i], sample).prev_sample
    t, t_next = diffusers_time.from_diffusers_sigma(sigma), diffusers_time.from_diffusers_sigma(sigma_next)
    ours = flow.euler_step(sample, diffusers_time.from_diffusers_velocity(model_output), t, t_next)
    torch.testing.assert_close(ours, theirs)
    torch.testing.assert_close(diffusers_time.to_diffusers_timestep(t), scheduler.timesteps[i].float(), atol=1e-3, rtol=0)


def test_classifier_free_guidance_scale_one_is_the_conditional_velocity():
    c, u = torch.randn(5), torch.randn(5)
    torch.testing.assert_close(flow.classifier_free_guidance(c, u, 1.0), c)
    torch.testing.assert_close(flow.classifier_free_guidance(c, u, 3.0), u + 3 * (c - u))


def two_point_velocity(x, t):
    """The exact velocity when the data is +1 with chance 0.8 and -1 with 0.2: E[x_1 | x_t] = tanh(t x / (1 - t)^2
    + log 2)."""
    t = flow._broadcast(t, x).clamp(max=1 - 1e-6)
    return (torch.tanh(t * x / (1 - t) ** 2 + math.log(2.0)) - x) / (1 - t)


def fresh_noise(shape, seed):
    return lambda step: flow.seeded_noise(shape, flow.step_seeds([seed], step))[0]


def test_stochastic_euler_keeps_the_data_distribution_and_unlike_the_ode_lets_a_sample_change_its_mode():
    """The ODE maps each noise to one mode by its value alone; with eta > 0 samples still land on -1 or +1 in the
    data's proportions (0.8 on +1: the marginals kept as the steps shrink), but a sample's fresh noise can carry it
    to the other mode."""
    noise = torch.randn(4000, generator=torch.Generator().manual_seed(0))
    ode = flow.euler_sample(two_point_velocity, noise, steps=30)
    threshold = noise[ode > 0].min()
    assert torch.equal(ode > 0, noise >= threshold)  # monotone: the starting noise decides the mode
    assert abs((ode > 0).float().mean().item() - 0.8) < 0.02
    for eta in (0.5, 1.0):
        sample = flow.euler_sample(two_point_velocity, noise, steps=100, eta=eta, step_noise=fresh_noise((4000,), 7))
        assert ((sample.abs() - 1).abs() < 0.05).float().mean() > 0.97  # on the data
        assert abs((sample > 0).float().mean().item() - 0.8) < 0.02  # in the data's proportions
        assert ((sample > 0) != (ode > 0)).float().mean() > 0.15  # the start no longer decides the mode
    again = flow.euler_sample(two_point_velocity, noise, steps=30, eta=0.5, step_noise=fresh_noise((4000,), 7))
    torch.testing.assert_close(again, flow.euler_sample(two_point_velocity, noise, steps=30, eta=0.5,
                                                        step_noise=fresh_noise((4000,), 7)))


def test_eta_zero_is_the_euler_ode_and_a_deterministic_sampler_or_a_wrong_eta_is_refused():
    noise = torch.randn(8, 5, generator=torch.Generator().manual_seed(1))
    plain = flow.euler_sample(two_point_velocity, noise, steps=6, shift=3.0)
    torch.testing.assert_close(flow.euler_sample(two_point_velocity, noise, steps=6, shift=3.0, eta=0.0,
                                                 step_noise=fresh_noise((8, 5), 3)), plain, atol=0, rtol=0)
    step = flow.stochastic_step(noise, two_point_velocity(noise, torch.full((8,), 0.3)), 0.3, 0.6, 0.0,
                                torch.randn(8, 5))
    torch.testing.assert_close(step, flow.euler_step(noise, two_point_velocity(noise, torch.full((8,), 0.3)), 0.3,
                                                     0.6))
    with pytest.raises(ConfigError, match="sampler 'unipc' is deterministic; eta=0.5 needs one of: euler"):
        flow.sampler("unipc", eta=0.5)
    with pytest.raises(ConfigError, match=r"eta=1.5 must be in \[0, 1\]"):
        flow.sampler("euler", eta=1.5)
    with pytest.raises(ConfigError, match="needs step_noise"):
        flow.euler_sample(two_point_velocity, noise, steps=3, eta=0.5)
    assert flow.step_seeds([4, 5], 0) != flow.step_seeds([4, 5], 1)
    assert flow.step_seeds([4, 5], 0)[1] == flow.step_seeds([5], 0)[0]
