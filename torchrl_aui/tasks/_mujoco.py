"""Helpers shared by the task suite's own MuJoCo environments."""
from __future__ import annotations

import os
from importlib import resources

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco import MujocoEnv


def asset_path(filename: str) -> str:
    """Absolute path of a model file.

    Args:
        filename: an absolute path (returned as is) or the name of a file
            shipped in ``torchrl_aui/tasks/assets``.
    """
    if os.path.isabs(filename):
        return filename
    return str(resources.files("torchrl_aui.tasks").joinpath("assets", filename))


def gymnasium_asset_path(filename: str) -> str:
    """Absolute path of a model file that gymnasium installs with its MuJoCo envs.

    Raises:
        FileNotFoundError: when the installed gymnasium has no such file.
    """
    import gymnasium.envs.mujoco as gym_mujoco

    folder = os.path.join(os.path.dirname(gym_mujoco.__file__), "assets")
    path = os.path.join(folder, filename)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"gymnasium ships no model file {filename!r}; available: {sorted(os.listdir(folder))}"
        )
    return path


def gym_env_factory(env_id: str, entry_point=None, max_episode_steps: int | None = None):
    """``make_base_env`` for :class:`~torchrl_aui.tasks.Task`: a TorchRL ``GymEnv`` of ``env_id``.

    With ``entry_point`` the id is first registered with gymnasium (once).
    """
    from torchrl.envs import GymEnv

    if entry_point is not None and env_id not in gym.registry:
        gym.register(env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)

    def make(device="cpu", **kwargs):
        return GymEnv(env_id, device=device, **kwargs)

    return make


class PetsMujocoEnv(MujocoEnv):
    """A :class:`MujocoEnv` whose reward is a function of ``(obs, action, next_obs)``.

    Subclasses set ``model_file`` (a file in ``torchrl_aui/tasks/assets`` or an
    absolute path), ``frame_skip`` and implement ``_get_obs``,
    ``reward(obs, action, next_obs)`` (numpy, one transition) and
    ``_reset_state()``. They may override :meth:`edit_spec` to change the
    model before it is compiled, and set ``sync_kinematics`` so that
    positions read after a step (``xpos``, ``site_xpos``...) belong to the
    post-step ``qpos`` rather than to the start of the last physics sub-step.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"]}
    model_file: str
    frame_skip: int
    sync_kinematics: bool = False

    def __init__(self, render_mode: str | None = None, width: int = 320, height: int = 240, **kwargs):
        super().__init__(
            asset_path(self.model_file),
            self.frame_skip,
            observation_space=None,
            render_mode=render_mode,
            width=width,
            height=height,
            **kwargs,
        )
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}
        from gymnasium.spaces import Box

        obs = self._get_obs()
        self.observation_space = Box(-np.inf, np.inf, shape=obs.shape, dtype=np.float64)

    def edit_spec(self, spec: mujoco.MjSpec) -> None:
        """Changes the model loaded from ``model_file`` before it is compiled."""

    def _initialize_simulation(self):
        if type(self).edit_spec is PetsMujocoEnv.edit_spec:
            return super()._initialize_simulation()
        spec = mujoco.MjSpec.from_file(self.fullpath)
        self.edit_spec(spec)
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        obs = self._get_obs()
        self.do_simulation(action, self.frame_skip)
        if self.sync_kinematics:
            mujoco.mj_kinematics(self.model, self.data)
        next_obs = self._get_obs()
        reward = float(self.reward(obs, action, next_obs))
        if self.render_mode == "human":
            self.render()
        return next_obs, reward, False, False, {}

    def reset_model(self):
        self._reset_state()
        return self._get_obs()

    def _get_reset_info(self):
        return {}
