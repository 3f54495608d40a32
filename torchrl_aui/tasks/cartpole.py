"""PETS Cartpole swing-up (the PETS paper's ``MBRLCartpole``), rebuilt for current MuJoCo."""
from __future__ import annotations

import numpy as np
import torch

from ._mujoco import PetsMujocoEnv, gym_env_factory
from .task import PETS_DECAYS_3X500, Preset, Task, register_task

POLE_LENGTH = 0.6
ENV_ID = "torchrl_aui/PetsCartpole-v0"


def _ee(x, theta, lib):
    return x - POLE_LENGTH * lib.sin(theta), -POLE_LENGTH * lib.cos(theta)


class PetsCartpoleEnv(PetsMujocoEnv):
    """Observation ``[x, theta, x_dot, theta_dot]``; the pole hangs down at ``theta = 0``.

    Reward ``exp(-|ee - (0, 0.6)|^2 / 0.6^2) - 0.01 |a|^2`` on the post-step state.
    """

    model_file = "pets_cartpole.xml"
    frame_skip = 2

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def _reset_state(self):
        qpos = self.init_qpos + self.np_random.normal(0.0, 0.1, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.normal(0.0, 0.1, size=self.model.nv)
        self.set_state(qpos, qvel)

    @staticmethod
    def reward(obs, action, next_obs):
        ex, ey = _ee(next_obs[0], next_obs[1], np)
        dist2 = ex**2 + (ey - POLE_LENGTH) ** 2
        return np.exp(-dist2 / POLE_LENGTH**2) - 0.01 * np.sum(np.square(action))


def cartpole_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    ex, ey = _ee(next_obs[..., 0], next_obs[..., 1], torch)
    dist2 = ex.square() + (ey - POLE_LENGTH).square()
    return torch.exp(-dist2 / POLE_LENGTH**2) - 0.01 * action.square().sum(-1)


def cartpole_preproc(obs: torch.Tensor) -> torch.Tensor:
    theta = obs[..., 1:2]
    return torch.cat([theta.sin(), theta.cos(), obs[..., :1], obs[..., 2:]], dim=-1)


_make = gym_env_factory(ENV_ID, PetsCartpoleEnv, 200)


CARTPOLE = register_task(
    Task(
        name="pets_cartpole",
        make_base_env=_make,
        obs_dim=4,
        action_dim=1,
        reward_fn=cartpole_reward,
        obs_preproc=cartpole_preproc,
        action_low=-3.0,
        action_high=3.0,
        description="PETS cartpole swing-up, 200 steps, dt 0.04",
        presets={
            "cpu": Preset(
                task_horizon=200, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=5, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X500, epochs=5,
                online_episodes=15,
            ),
            "large": Preset(
                task_horizon=200, plan_horizon=25, population=200, elites=20,
                iterations=5, particles=10, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X500, epochs=5,
                online_episodes=15,
            ),
            "paper": Preset(
                task_horizon=200, plan_horizon=25, population=400, elites=40,
                iterations=5, particles=20, hidden=500, num_layers=3,
                weight_decays=PETS_DECAYS_3X500, epochs=5,
                online_episodes=15,
            ),
            # iCEM (Pinneri et al. 2020) on the cpu / large models: 100 candidates decaying by 1.25 over 3
            # iterations, 10 elites (3 kept), colored noise beta 2: 254 candidates per plan against CEM's
            # 300 (cpu) and 1000 (large)
            "icem_cpu": Preset(
                task_horizon=200, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=5, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X500, epochs=5,
                online_episodes=15, planner="icem",
            ),
            "icem_large": Preset(
                task_horizon=200, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=10, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X500, epochs=5,
                online_episodes=15, planner="icem",
            ),
        },
    )
)
