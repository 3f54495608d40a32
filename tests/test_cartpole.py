"""The PETS Cartpole task: reward, input processing, physics facts and packaged assets."""
from __future__ import annotations

import math
import os
from importlib import resources

import numpy as np
import pytest
import torch

from torchrl_aui.tasks import get_task, make_env
from torchrl_aui.tasks._mujoco import asset_path
from torchrl_aui.tasks.cartpole import PetsCartpoleEnv, cartpole_preproc, cartpole_reward


@pytest.fixture
def env():
    return make_env("pets_cartpole", seed=0)


def _gym(env):
    return env.base_env._env.unwrapped


def test_torch_reward_matches_env_reward_on_random_rollouts(env):
    td = env.rollout(400, break_when_any_done=False)
    assert td.shape == (400,)
    torch_reward = cartpole_reward(td["observation"], td["action"], td["next", "observation"])
    torch.testing.assert_close(torch_reward, td["next", "reward"].squeeze(-1), atol=1e-5, rtol=0)
    assert torch_reward.std() > 1e-3


def test_task_reward_is_the_torch_reward_and_matches_numpy():
    task = get_task("pets_cartpole")
    assert task.reward_fn is cartpole_reward
    obs = torch.randn(64, 4, dtype=torch.float64) * 2
    nxt = torch.randn(64, 4, dtype=torch.float64) * 2
    act = torch.rand(64, 1, dtype=torch.float64) * 6 - 3
    expected = [PetsCartpoleEnv.reward(o, a, n) for o, a, n in zip(obs.numpy(), act.numpy(), nxt.numpy())]
    torch.testing.assert_close(cartpole_reward(obs, act, nxt), torch.tensor(expected, dtype=torch.float64))


def test_reward_is_one_with_pole_upright_and_no_action():
    upright = torch.tensor([0.0, math.pi, 0.0, 0.0])
    hanging = torch.tensor([0.0, 0.0, 0.0, 0.0])
    zero = torch.zeros(1)
    assert cartpole_reward(hanging, zero, upright).item() == pytest.approx(1.0)
    assert cartpole_reward(hanging, zero, hanging).item() == pytest.approx(math.exp(-4.0))
    assert cartpole_reward(upright, torch.ones(1), upright).item() == pytest.approx(0.99)


def test_obs_preproc_layout(batch_shape):
    obs = torch.randn(*batch_shape, 4)
    feat = cartpole_preproc(obs)
    assert feat.shape == (*batch_shape, 5)
    x, theta, x_dot, theta_dot = obs.unbind(-1)
    expected = torch.stack([theta.sin(), theta.cos(), x, x_dot, theta_dot], dim=-1)
    torch.testing.assert_close(feat, expected)
    task = get_task("pets_cartpole")
    assert task.obs_preproc is cartpole_preproc
    assert task.model_in_dim == 5 + task.action_dim


def test_timestep_is_0_04(env):
    gym_env = _gym(env)
    assert gym_env.dt == pytest.approx(0.04)
    assert gym_env.model.opt.timestep * gym_env.frame_skip == pytest.approx(0.04)
    td = env.reset()
    t0 = gym_env.data.time
    env.rollout(5, auto_reset=False, tensordict=td)
    assert gym_env.data.time - t0 == pytest.approx(5 * 0.04, abs=1e-9)


def test_episode_truncates_after_200_steps(env):
    td = env.rollout(1000)
    assert td.shape == (200,)
    assert not td["next", "terminated"].any()
    truncated = td["next", "truncated"].squeeze(-1)
    assert truncated[-1] and not truncated[:-1].any()
    torch.testing.assert_close(td["next", "done"].squeeze(-1), truncated)


def test_action_range_is_plus_minus_3_and_clipped(env):
    low, high = env.action_spec.space.low, env.action_spec.space.high
    torch.testing.assert_close(low, torch.tensor([-3.0]))
    torch.testing.assert_close(high, torch.tensor([3.0]))
    gym_env = _gym(env)
    np.testing.assert_allclose(gym_env.model.actuator_ctrlrange, [[-3.0, 3.0]])
    torch.testing.assert_close(get_task("pets_cartpole").action_bounds(), (low, high))

    def first_step(action):
        gym_env.reset(seed=3)
        return gym_env.step(np.array([action]))[0]

    np.testing.assert_array_equal(first_step(10.0), first_step(3.0))
    np.testing.assert_array_equal(first_step(-10.0), first_step(-3.0))
    assert not np.allclose(first_step(3.0), first_step(1.0))


def test_reset_noise_is_gaussian_with_std_0_1(env):
    n = 400
    obs = torch.stack([env.reset()["observation"] for _ in range(n)])
    assert obs.shape == (n, 4)
    std, mean = obs.std(0), obs.mean(0)
    # std of the sample std is ~0.1 / sqrt(2n) = 0.0035; of the mean 0.1 / sqrt(n) = 0.005
    assert torch.all((std - 0.1).abs() < 0.02), std
    assert torch.all(mean.abs() < 0.03), mean
    assert len({tuple(o.tolist()) for o in obs}) == n


def test_seeded_envs_reset_identically():
    a = make_env("pets_cartpole", seed=5).reset()["observation"]
    b = make_env("pets_cartpole", seed=5).reset()["observation"]
    c = make_env("pets_cartpole", seed=6).reset()["observation"]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_model_xml_is_package_data(env):
    path = asset_path("pets_cartpole.xml")
    assert os.path.isfile(path)
    package_dir = resources.files("torchrl_aui.tasks")
    assert os.path.samefile(path, str(package_dir.joinpath("assets", "pets_cartpole.xml")))
    assert os.path.samefile(_gym(env).fullpath, path)
    with open(path) as f:
        assert "<mujoco" in f.read()


def test_observation_spec_and_dtype(env):
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert td["observation"].shape == (4,)
    task = get_task("pets_cartpole")
    assert (task.obs_dim, task.action_dim) == (4, 1)
