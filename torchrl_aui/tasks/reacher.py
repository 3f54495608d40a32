"""PETS Reacher3D: a 7-DOF arm in zero gravity reaching a re-sampled 3-D goal."""
from __future__ import annotations

import numpy as np
import torch

from ._mujoco import PetsMujocoEnv, gym_env_factory
from .task import DECAYS_3X200, PETS_DECAYS_4X200, Preset, Task, register_task

ENV_ID = "torchrl_aui/PetsReacher3D-v0"
TARGET_HOME = (0.55, 0.0, -0.15)
LINKS = (0.1, 0.4, 0.321, 0.17)
GOAL_STD = 0.1
CTRL_COST = 0.01

__all__ = ["PetsReacherEnv", "reacher_fk", "reacher_reward", "REACHER"]


def _rot_x(v, q):
    x, y, z = v
    c, s = q.cos(), q.sin()
    return x, c * y - s * z, s * y + c * z


def _rot_y(v, q):
    x, y, z = v
    c, s = q.cos(), q.sin()
    return c * x + s * z, y, -s * x + c * z


def _rot_z(v, q):
    x, y, z = v
    c, s = q.cos(), q.sin()
    return c * x - s * y, s * x + c * y, z


def _shift_x(v, length):
    return v[0] + length, v[1], v[2]


def reacher_fk(joints: torch.Tensor) -> torch.Tensor:
    """World position of the fingertip site ``ee`` for arm angles ``[..., 7]``.

    The arm in ``pets_reacher.xml``: pan about z, then 0.1 m along x to the
    lift (y) and upper-arm roll (x) joints, 0.4 m to elbow flex (y) and
    forearm roll (x), 0.321 m to wrist flex (y) and wrist roll (x), and the
    fingertip 0.17 m further along x.

    Returns:
        ``[..., 3]`` positions.
    """
    q = joints.unbind(-1)
    zero = torch.zeros_like(q[0])
    v = (zero + LINKS[3], zero, zero)
    v = _rot_y(_rot_x(v, q[6]), q[5])
    v = _rot_y(_rot_x(_shift_x(v, LINKS[2]), q[4]), q[3])
    v = _rot_y(_rot_x(_shift_x(v, LINKS[1]), q[2]), q[1])
    v = _rot_z(_shift_x(v, LINKS[0]), q[0])
    return torch.stack(v, -1)


def reacher_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``-|ee - goal|^2 - 0.01 |a|^2`` on the post-step arm angles and goal."""
    goal = next_obs[..., 7:10] + next_obs.new_tensor(TARGET_HOME)
    dist2 = (reacher_fk(next_obs[..., :7]) - goal).square().sum(-1)
    return -dist2 - CTRL_COST * action.square().sum(-1)


class PetsReacherEnv(PetsMujocoEnv):
    """Observation ``[qpos (7 arm + 3 target slides), arm qvel (7)]`` (17).

    Each reset puts the arm at rest in its zero pose and the goal at
    ``TARGET_HOME + N(0, 0.1^2 I)``. Reward ``-|ee - goal|^2 - 0.01 |a|^2``
    with the fingertip and goal read from MuJoCo's sites after the step.
    """

    model_file = "pets_reacher.xml"
    frame_skip = 2
    sync_kinematics = True

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel[:7]]).astype(np.float64)

    def _reset_state(self):
        qpos = self.init_qpos.copy()
        qpos[7:10] += self.np_random.normal(0.0, GOAL_STD, size=3)
        self.set_state(qpos, np.zeros(self.model.nv))

    def reward(self, obs, action, next_obs):
        dist = self.data.site("ee").xpos - self.data.site("target").xpos
        return -np.sum(np.square(dist)) - CTRL_COST * np.sum(np.square(action))


_make = gym_env_factory(ENV_ID, PetsReacherEnv, 150)


REACHER = register_task(
    Task(
        name="pets_reacher",
        make_base_env=_make,
        obs_dim=17,
        action_dim=7,
        reward_fn=reacher_reward,
        action_low=-20.0,
        action_high=20.0,
        description="PETS Reacher3D: 7-DOF arm to a random 3-D goal, 150 steps, dt 0.02",
        presets={
            "cpu": Preset(
                task_horizon=150, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=5, hidden=200, num_layers=3,
                weight_decays=DECAYS_3X200, online_episodes=15,
            ),
            "large": Preset(
                task_horizon=150, plan_horizon=25, population=200, elites=20,
                iterations=5, particles=10, hidden=200, num_layers=3,
                weight_decays=DECAYS_3X200, online_episodes=15,
            ),
            # iCEM at the `large` particle count: 100 candidates decaying by 1.25 over 3 iterations, 10
            # elites (3 kept), colored noise beta 2; 0.255 of `large` CEM's model FLOPs. It does not solve
            # Reacher: -127.4 against `large`'s -58.1 on one 10-episode model, 3 seeds (docs/results.md)
            "icem_large": Preset(
                task_horizon=150, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=10, hidden=200, num_layers=3,
                weight_decays=DECAYS_3X200, online_episodes=30, planner="icem",
            ),
            "paper": Preset(
                task_horizon=150, plan_horizon=25, population=400, elites=40,
                iterations=5, particles=20, hidden=200, num_layers=4,
                weight_decays=PETS_DECAYS_4X200, online_episodes=100,
            ),
        },
    )
)
