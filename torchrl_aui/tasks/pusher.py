"""PETS Pusher: a 7-DOF arm in zero gravity pushing a cylinder to a fixed goal."""
from __future__ import annotations

import mujoco
import numpy as np
import torch

from ._mujoco import PetsMujocoEnv, gym_env_factory, gymnasium_asset_path
from .task import PETS_DECAYS_3X200, Preset, Task, register_task

ENV_ID = "torchrl_aui/PetsPusher-v0"
GOAL = (0.45, -0.05, -0.323)
OBJECT_START = (-0.25, 0.15)
OBJECT_START_STD = 0.025
OBJECT_DENSITY = 300.0
TIP_WEIGHT, GOAL_WEIGHT, CTRL_COST = 0.5, 1.25, 0.1

__all__ = ["PetsPusherEnv", "pusher_cost", "pusher_reward", "PUSHER"]


def pusher_cost(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """PETS' planner cost ``0.5 |tip - obj|_1 + 1.25 |goal - obj|_1 + 0.1 |a|^2`` on ``next_obs``."""
    tip, obj = next_obs[..., 14:17], next_obs[..., 17:20]
    goal = next_obs.new_tensor(GOAL)
    return (
        TIP_WEIGHT * (tip - obj).abs().sum(-1)
        + GOAL_WEIGHT * (goal - obj).abs().sum(-1)
        + CTRL_COST * action.square().sum(-1)
    )


def pusher_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """The negative of :func:`pusher_cost`."""
    return -pusher_cost(obs, action, next_obs)


class PetsPusherEnv(PetsMujocoEnv):
    """Observation ``[arm qpos (7), arm qvel (7), tip (3), object (3)]`` (20).

    The model is gymnasium's ``pusher.xml`` (the file PETS used) with the
    object's two geoms replaced by one colliding cylinder of density
    ``OBJECT_DENSITY`` (0.24 kg): at the original 1e-5 kg/m^3 (1.3e-8 kg)
    the gripper passes through it on current MuJoCo. "tip" is the frame of
    the ``tips_arm`` body and "object" the frame of the ``object`` body, as
    PETS reads them, refreshed after the step. The object's slide joints
    start at ``(slide_y, slide_x) = (-0.25, 0.15) + N(0, 0.025^2)`` from its
    home (world ``(0.60, -0.30)``); the goal is fixed at ``GOAL``. Reward
    ``-(0.5 |tip - obj|_1 + 1.25 |goal - obj|_1 + 0.1 |a|^2)`` on the
    post-step state.
    """

    model_file = gymnasium_asset_path("pusher.xml")
    frame_skip = 4
    sync_kinematics = True

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Keeps one colliding object cylinder and gives it a realistic density."""
        geoms = spec.body("object").geoms
        for g in geoms:
            if g.type != mujoco.mjtGeom.mjGEOM_CYLINDER:
                spec.delete(g)
            else:
                g.density = OBJECT_DENSITY

    def _get_obs(self):
        return np.concatenate([
            self.data.qpos[:7],
            self.data.qvel[:7],
            self.data.body("tips_arm").xpos,
            self.data.body("object").xpos,
        ]).astype(np.float64)

    def _reset_state(self):
        qpos = self.init_qpos.copy()
        qpos[-4:-2] = np.asarray(OBJECT_START) + self.np_random.normal(0.0, OBJECT_START_STD, size=2)
        qpos[-2:] = 0.0
        qvel = self.init_qvel + self.np_random.uniform(-0.005, 0.005, size=self.model.nv)
        qvel[-4:] = 0.0
        self.set_state(qpos, qvel)

    def reward(self, obs, action, next_obs):
        tip, obj = self.data.body("tips_arm").xpos, self.data.body("object").xpos
        goal = np.asarray(GOAL)
        cost = (
            TIP_WEIGHT * np.abs(tip - obj).sum()
            + GOAL_WEIGHT * np.abs(goal - obj).sum()
            + CTRL_COST * np.square(action).sum()
        )
        return -cost


_make = gym_env_factory(ENV_ID, PetsPusherEnv, 150)


PUSHER = register_task(
    Task(
        name="pets_pusher",
        make_base_env=_make,
        obs_dim=20,
        action_dim=7,
        reward_fn=pusher_reward,
        action_low=-2.0,
        action_high=2.0,
        description="PETS Pusher: push a cylinder to a fixed goal, 150 steps, dt 0.04",
        presets={
            "cpu": Preset(
                task_horizon=150, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=5, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X200, online_episodes=15,
            ),
            # the Reacher `large` planner: on a 10-episode model it scored -110.9 / -102.0 / -128.0 where
            # `icem_large` scored -117.6 / -151.9 / -150.0 (docs/results.md)
            "large": Preset(
                task_horizon=150, plan_horizon=25, population=200, elites=20,
                iterations=5, particles=10, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X200, online_episodes=30,
            ),
            # iCEM at the `large` particle count: 100 candidates decaying by 1.25 over 3 iterations, 10
            # elites (3 kept), colored noise beta 2; 0.255 of `large` CEM's model FLOPs
            "icem_large": Preset(
                task_horizon=150, plan_horizon=25, population=100, elites=10,
                iterations=3, particles=10, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X200, online_episodes=30, planner="icem",
            ),
            "paper": Preset(
                task_horizon=150, plan_horizon=25, population=500, elites=50,
                iterations=5, particles=20, hidden=200, num_layers=3,
                weight_decays=PETS_DECAYS_3X200, online_episodes=100,
            ),
        },
    )
)
