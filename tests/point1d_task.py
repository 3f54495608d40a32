"""The tiny task of the tests, ``test_point1d``: importing this module registers it (``--import point1d_task``)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from torchrl.envs import GymEnv

from torchrl_aui.tasks import Preset, Task, register_task

TINY_ID = "torchrl_aui_test/Point1D-v0"


class Point1D(gym.Env):
    """x' = x + 0.2 a, reward -(x' - 1)^2, start near 0; 30 steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.normal(0.0, 0.1, size=1)
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.x + 0.2 * np.clip(action, -1, 1).astype(np.float64)
        return self.x.copy(), float(-((self.x[0] - 1.0) ** 2)), False, False, {}


if TINY_ID not in gym.registry:
    gym.register(TINY_ID, entry_point=Point1D, max_episode_steps=30)

TINY = register_task(
    Task(
        name="test_point1d",
        make_base_env=lambda device="cpu", **kw: GymEnv(TINY_ID, device=device, **kw),
        obs_dim=1,
        action_dim=1,
        reward_fn=lambda o, a, n: -(n[..., 0] - 1.0).square(),
        action_low=-1.0,
        action_high=1.0,
        presets={"cpu": Preset(task_horizon=30, plan_horizon=8, population=30, elites=5, iterations=2,
                               particles=2, ensemble_size=2, hidden=16, num_layers=2,
                               weight_decays=(0.0, 0.0, 0.0), epochs=20, batch_size=16,
                               online_episodes=2)},
    ),
    overwrite=True,
)
