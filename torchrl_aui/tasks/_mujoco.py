"""Helpers shared by the task suite's own MuJoCo environments."""
from __future__ import annotations

from importlib import resources

import numpy as np
from gymnasium.envs.mujoco import MujocoEnv


def asset_path(filename: str) -> str:
    """Absolute path of a model file shipped in ``torchrl_aui/tasks/assets``."""
    return str(resources.files("torchrl_aui.tasks").joinpath("assets", filename))


class PetsMujocoEnv(MujocoEnv):
    """A :class:`MujocoEnv` whose model file ships with this package.

    Subclasses set ``model_file``, ``frame_skip`` and implement ``_get_obs``,
    ``reward(obs, action, next_obs)`` (numpy, one transition) and
    ``_reset_state()``.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"]}
    model_file: str
    frame_skip: int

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
        self.metadata["render_fps"] = int(round(1.0 / self.dt))
        from gymnasium.spaces import Box

        obs = self._get_obs()
        self.observation_space = Box(-np.inf, np.inf, shape=obs.shape, dtype=np.float64)

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), self.action_space.low, self.action_space.high)
        obs = self._get_obs()
        self.do_simulation(action, self.frame_skip)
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
