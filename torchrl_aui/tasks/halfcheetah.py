"""PETS HalfCheetah: gymnasium's half-cheetah model with the PETS observation and reward."""
from __future__ import annotations

import numpy as np
import torch

from ._mujoco import PetsMujocoEnv, gym_env_factory, gymnasium_asset_path
from .task import DECAYS_3X200, PETS_DECAYS_4X200, Preset, Task, register_task

ENV_ID = "torchrl_aui/PetsHalfCheetah-v0"
CTRL_COST = 0.1
RESET_STD = 0.001

__all__ = [
    "PetsHalfCheetahEnv",
    "halfcheetah_reward",
    "halfcheetah_preproc",
    "halfcheetah_postproc",
    "halfcheetah_targ_proc",
    "upside_down",
    "HALFCHEETAH",
]


def halfcheetah_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Forward velocity ``next_obs[0]`` minus ``0.1 |a|^2``."""
    return next_obs[..., 0] - CTRL_COST * action.square().sum(-1)


def halfcheetah_preproc(obs: torch.Tensor) -> torch.Tensor:
    """Model features ``[rootz, sin rooty, cos rooty, joints, qvel]`` (18); the velocity obs[0] is dropped."""
    angle = obs[..., 2:3]
    return torch.cat([obs[..., 1:2], angle.sin(), angle.cos(), obs[..., 3:]], dim=-1)


def halfcheetah_postproc(obs: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """``[pred[0], obs[1:] + pred[1:]]``: the forward velocity is predicted outright."""
    return torch.cat([pred[..., :1], obs[..., 1:] + pred[..., 1:]], dim=-1)


def halfcheetah_targ_proc(obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``[next[0], next[1:] - obs[1:]]``, the inverse of :func:`halfcheetah_postproc`."""
    return torch.cat([next_obs[..., :1], next_obs[..., 1:] - obs[..., 1:]], dim=-1)


def upside_down(obs: torch.Tensor) -> torch.Tensor:
    """Whether the cheetah lies on its back: ``cos(rooty) < 0``, the torso turned more than 90 degrees.

    A planner can learn to flip the cheetah and push itself along on its back, a local optimum of PETS' reward
    (docs/results/halfcheetah.md, "On its back").

    Examples:
        >>> import math
        >>> obs = torch.zeros(3, 18)
        >>> obs[1, 2], obs[2, 2] = math.pi, 2 * math.pi + 0.1
        >>> upside_down(obs).tolist()
        [False, True, False]
    """
    return obs[..., 2].cos() < 0


class PetsHalfCheetahEnv(PetsMujocoEnv):
    """Observation ``[(x_t - x_{t-1}) / dt, qpos[1:], qvel]`` (18), dt = 0.05.

    The first entry is 0 right after a reset. Reset noise ``N(0, 0.001^2)``
    on every qpos and qvel entry. Reward ``next_obs[0] - 0.1 |a|^2``.
    """

    model_file = gymnasium_asset_path("half_cheetah.xml")
    frame_skip = 5
    _prev_x = 0.0

    def _get_obs(self):
        velocity = (self.data.qpos[0] - self._prev_x) / self.dt
        return np.concatenate([[velocity], self.data.qpos[1:], self.data.qvel]).astype(np.float64)

    def do_simulation(self, ctrl, n_frames):
        self._prev_x = float(self.data.qpos[0])
        super().do_simulation(ctrl, n_frames)

    def _reset_state(self):
        qpos = self.init_qpos + self.np_random.normal(0.0, RESET_STD, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.normal(0.0, RESET_STD, size=self.model.nv)
        self.set_state(qpos, qvel)
        self._prev_x = float(self.data.qpos[0])

    @staticmethod
    def reward(obs, action, next_obs):
        return next_obs[0] - CTRL_COST * np.sum(np.square(action))


_make = gym_env_factory(ENV_ID, PetsHalfCheetahEnv, 1000)


CPU_PRESET = Preset(
    task_horizon=1000, plan_horizon=30, population=100, elites=10,
    iterations=3, particles=5, hidden=200, num_layers=3,
    weight_decays=DECAYS_3X200, online_episodes=10,
)
PAPER_PRESET = Preset(
    task_horizon=1000, plan_horizon=30, population=500, elites=50,
    iterations=5, particles=20, hidden=200, num_layers=4,
    weight_decays=PETS_DECAYS_4X200, online_episodes=300,
)
# The recipe that trains on one CPU core (docs/results/halfcheetah.md): iCEM's 100 candidates decaying by 1.25
# over 3 iterations, 5 particles, the 3x200 ensemble: 7.0e9 model FLOPs and 0.13 s per plan (one thread, AMD EPYC)
# against the `cpu` CEM's 8.3e9 and 0.15 s. Trained with a 50 % Spread budget for data collection.
ICEM_CPU_PRESET = Preset(
    task_horizon=1000, plan_horizon=30, population=100, elites=10,
    iterations=3, particles=5, hidden=200, num_layers=3,
    weight_decays=DECAYS_3X200, online_episodes=100, planner="icem",
)

# icem_cpu with the model's predicted means clamped to the range of the training states (state_margin 0), so that
# the planner cannot choose actions for the rewards of diverging rollouts (docs/results/halfcheetah.md, "Why the
# curve fell").
ICEM_CLAMP_PRESET = ICEM_CPU_PRESET.replace(state_margin=0.0)

# icem_clamp with the torso's pitch obs[2] left out of the clamp: the model reads it as sin and cos, and a clamp to
# the pitch seen so far keeps every imagined cheetah from turning further than the real one has (docs/results/
# halfcheetah.md, "The pitch left free").
ICEM_CLAMP_PITCH_PRESET = ICEM_CLAMP_PRESET.replace(unclamped_dims=(2,))

HALFCHEETAH = register_task(
    Task(
        name="pets_halfcheetah",
        make_base_env=_make,
        obs_dim=18,
        action_dim=6,
        reward_fn=halfcheetah_reward,
        obs_preproc=halfcheetah_preproc,
        obs_postproc=halfcheetah_postproc,
        targ_proc=halfcheetah_targ_proc,
        action_low=-1.0,
        action_high=1.0,
        description="PETS HalfCheetah: run forward, 1000 steps, dt 0.05",
        presets={"cpu": CPU_PRESET, "paper": PAPER_PRESET, "icem_cpu": ICEM_CPU_PRESET,
                 "icem_clamp": ICEM_CLAMP_PRESET, "icem_clamp_pitch": ICEM_CLAMP_PITCH_PRESET},
    )
)
