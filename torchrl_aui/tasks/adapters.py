"""Tasks for stock gymnasium and dm_control environments.

Each reward is the environment's own, rewritten as a batched torch function
of ``(obs, action, next_obs)``; where the stock observation lacks a quantity
the reward needs, the observation option that exposes it is chosen (see
``docs/tasks.md``).
"""
from __future__ import annotations

import functools
import math

import gymnasium as gym
import mujoco
import numpy as np
import torch
from torchrl.envs import CatTensors, Compose, DoubleToFloat, GymWrapper, TransformedEnv

from . import halfcheetah as _hc
from ._mujoco import gym_env_factory
from .task import PETS_DECAYS_3X200, PETS_DECAYS_3X500, Preset, Task, register_task

__all__ = [
    "tolerance",
    "PlanarComSpeed",
    "XVelocityObservation",
    "gym_pusher_reward",
    "inverted_pendulum_reward",
    "inverted_pendulum_termination",
    "dmc_cartpole_swingup_reward",
    "dmc_cheetah_speed",
    "dmc_cheetah_preproc",
    "dmc_cheetah_run_reward",
]



def _presets(*, task_horizon: int, plan_horizon: int, paper_pop: int, paper_hidden: int,
             paper_layers: int, weight_decays: tuple, cpu_episodes: int,
             paper_episodes: int) -> dict[str, Preset]:
    """``cpu`` (100/10, 3 iterations, 5 particles, 3x200) and PETS-sized ``paper`` presets."""
    return {
        "cpu": Preset(
            task_horizon=task_horizon, plan_horizon=plan_horizon, population=100, elites=10,
            iterations=3, particles=5, hidden=200, num_layers=3,
            weight_decays=weight_decays, online_episodes=cpu_episodes,
        ),
        "paper": Preset(
            task_horizon=task_horizon, plan_horizon=plan_horizon, population=paper_pop,
            elites=paper_pop // 10, iterations=5, particles=20, hidden=paper_hidden,
            num_layers=paper_layers, weight_decays=weight_decays, online_episodes=paper_episodes,
        ),
    }


class XVelocityObservation(gym.Wrapper):
    """Prepends gymnasium's ``info["x_velocity"]`` to the observation (0 after a reset).

    ``HalfCheetah-v5``'s reward ``x_velocity - 0.1 |a|^2`` needs the root's
    displacement over the step, which its default observation drops. The
    alternative, ``exclude_current_positions_from_observation=False`` and
    ``(x' - x) / dt``, loses precision once ``x`` is cast to float32 (about
    ``2.4e-6 |x|`` per step, beyond 1e-5 after a few metres).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, shape=(space.shape[0] + 1,), dtype=space.dtype
        )

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return np.concatenate([[0.0], obs]), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return np.concatenate([[info["x_velocity"]], obs]), reward, terminated, truncated, info


def _make_gym_halfcheetah(device="cpu", **kwargs):
    return GymWrapper(XVelocityObservation(gym.make("HalfCheetah-v5", **kwargs)), device=device)


register_task(
    Task(
        name="gym_halfcheetah",
        make_base_env=_make_gym_halfcheetah,
        obs_dim=18,
        action_dim=6,
        reward_fn=_hc.halfcheetah_reward,
        obs_preproc=_hc.halfcheetah_preproc,
        obs_postproc=_hc.halfcheetah_postproc,
        targ_proc=_hc.halfcheetah_targ_proc,
        action_low=-1.0,
        action_high=1.0,
        description="gymnasium HalfCheetah-v5, obs [x_velocity, qpos[1:], qvel], 1000 steps, dt 0.05",
        presets={"cpu": _hc.CPU_PRESET, "paper": _hc.PAPER_PRESET, "icem_cpu": _hc.ICEM_CPU_PRESET,
                 "icem_clamp": _hc.ICEM_CLAMP_PRESET, "icem_clamp_pitch": _hc.ICEM_CLAMP_PITCH_PRESET},
    )
)


def gym_pusher_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``Pusher-v5``: ``-0.5 |obj - tip|_2 - |obj - goal|_2 - 0.1 |a|^2`` on the post-step obs."""
    tip, obj, goal = next_obs[..., 14:17], next_obs[..., 17:20], next_obs[..., 20:23]
    return (
        -0.5 * torch.linalg.vector_norm(obj - tip, dim=-1)
        - torch.linalg.vector_norm(obj - goal, dim=-1)
        - 0.1 * action.square().sum(-1)
    )


_make_gym_pusher = gym_env_factory("Pusher-v5")


register_task(
    Task(
        name="gym_pusher",
        make_base_env=_make_gym_pusher,
        obs_dim=23,
        action_dim=7,
        reward_fn=gym_pusher_reward,
        action_low=-2.0,
        action_high=2.0,
        description="gymnasium Pusher-v5, 100 steps, dt 0.05",
        presets=_presets(task_horizon=100, plan_horizon=25, paper_pop=500, paper_hidden=200, paper_layers=3,
                         weight_decays=PETS_DECAYS_3X200, cpu_episodes=15, paper_episodes=100),
    )
)

INVERTED_PENDULUM_MAX_ANGLE = 0.2


def inverted_pendulum_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """``InvertedPendulum-v5`` ends when the next obs is not finite or ``|angle| > 0.2``."""
    return ~torch.isfinite(next_obs).all(-1) | (next_obs[..., 1].abs() > INVERTED_PENDULUM_MAX_ANGLE)


def inverted_pendulum_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """1 for a step that does not terminate, 0 for one that does."""
    alive = ~inverted_pendulum_termination(obs, action, next_obs)
    return alive.to(next_obs.dtype)


_make_gym_invertedpendulum = gym_env_factory("InvertedPendulum-v5")


register_task(
    Task(
        name="gym_invertedpendulum",
        make_base_env=_make_gym_invertedpendulum,
        obs_dim=4,
        action_dim=1,
        reward_fn=inverted_pendulum_reward,
        termination_fn=inverted_pendulum_termination,
        action_low=-3.0,
        action_high=3.0,
        description="gymnasium InvertedPendulum-v5 (terminates when |angle| > 0.2), 1000 steps, dt 0.04",
        presets=_presets(task_horizon=1000, plan_horizon=25, paper_pop=400, paper_hidden=500, paper_layers=3,
                         weight_decays=PETS_DECAYS_3X500, cpu_episodes=10, paper_episodes=15),
    )
)



_DMC_VALUE_AT_MARGIN = 0.1


def _sigmoid(x: torch.Tensor, value_at_1: float, sigmoid: str) -> torch.Tensor:
    if sigmoid == "gaussian":
        scale = math.sqrt(-2 * math.log(value_at_1))
        return torch.exp(-0.5 * (x * scale).square())
    if sigmoid == "linear":
        scaled = x * (1 - value_at_1)
        return torch.where(scaled.abs() < 1, 1 - scaled, torch.zeros_like(scaled))
    if sigmoid == "quadratic":
        scaled = x * math.sqrt(1 - value_at_1)
        return torch.where(scaled.abs() < 1, 1 - scaled.square(), torch.zeros_like(scaled))
    raise ValueError(f"unknown sigmoid {sigmoid!r}; known: ['gaussian', 'linear', 'quadratic']")


def tolerance(x: torch.Tensor, bounds: tuple[float, float] = (0.0, 0.0), margin: float = 0.0,
              sigmoid: str = "gaussian", value_at_margin: float = _DMC_VALUE_AT_MARGIN) -> torch.Tensor:
    """Torch version of ``dm_control.utils.rewards.tolerance``.

    1 inside ``bounds``; outside, a sigmoid of the distance to the nearest
    bound in units of ``margin`` that equals ``value_at_margin`` at one margin.
    """
    lower, upper = bounds
    in_bounds = (lower <= x) & (x <= upper)
    if margin == 0:
        return in_bounds.to(x.dtype)
    d = torch.where(x < lower, lower - x, x - upper) / margin
    return torch.where(in_bounds, torch.ones_like(x), _sigmoid(d, value_at_margin, sigmoid))


def _make_dmc(domain: str, task: str, keys: list[str], device="cpu", **kwargs):
    from torchrl.envs.libs.dm_control import DMControlEnv

    n_sub_steps = kwargs.pop("n_sub_steps", None)
    if n_sub_steps is not None:
        kwargs["environment_kwargs"] = {**kwargs.get("environment_kwargs", {}), "n_sub_steps": n_sub_steps}
    env = DMControlEnv(domain, task, device=device, **kwargs)
    return TransformedEnv(env, Compose(CatTensors(keys, "observation"), DoubleToFloat()))


def dmc_cartpole_swingup_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """dm_control ``cartpole-swingup``'s smooth reward on ``[x, cos, sin, x_dot, angle_dot]``.

    ``upright * small_control * small_velocity * centered`` with
    ``upright = (cos + 1) / 2``, ``centered = (1 + tol(x, margin=2)) / 2``,
    ``small_control = (4 + tol(a, margin=1, quadratic, 0)) / 5`` and
    ``small_velocity = (1 + tol(angle_dot, margin=5)) / 2``.
    """
    upright = (next_obs[..., 1] + 1) / 2
    centered = (1 + tolerance(next_obs[..., 0], margin=2)) / 2
    small_control = (4 + tolerance(action[..., 0], margin=1, value_at_margin=0, sigmoid="quadratic")) / 5
    small_velocity = (1 + tolerance(next_obs[..., 4], margin=5)) / 2
    return upright * small_control * small_velocity * centered


register_task(
    Task(
        name="dmc_cartpole_swingup",
        make_base_env=functools.partial(_make_dmc, "cartpole", "swingup", ["position", "velocity"]),
        obs_dim=5,
        action_dim=1,
        reward_fn=dmc_cartpole_swingup_reward,
        action_low=-1.0,
        action_high=1.0,
        description="dm_control cartpole-swingup, obs [x, cos, sin, x_dot, angle_dot], 1000 steps, dt 0.01",
        presets=_presets(task_horizon=1000, plan_horizon=25, paper_pop=400, paper_hidden=500, paper_layers=3,
                         weight_decays=PETS_DECAYS_3X500, cpu_episodes=10, paper_episodes=15),
    )
)

DMC_RUN_SPEED = 10.0


class PlanarComSpeed:
    """Horizontal speed of a planar model's centre of mass, as a batched torch function.

    For a model that moves in the x-z plane (hinges about ``+-y`` at their
    body's origin, body frames turned only about y, slides only above the
    first hinge), the subtree centre of mass of ``root`` is
    ``x = sum_s M_s d_s q_s + sum_k (cos t_k w_kx + sin t_k w_kz) + const``
    (divided by the subtree mass), with ``t_k`` body k's pitch, ``w_k`` its
    own ``mass * ipos`` plus its children's ``subtree mass * body_pos``, and
    ``M_s d_s`` a slide's subtree mass times its x direction. Its time
    derivative is MuJoCo's ``subtreelinvel`` x, exactly.

    Args:
        model: a compiled MuJoCo model.
        root: the body whose subtree is measured; its parent must be the world.

    Raises:
        ValueError: when the model is not planar in that sense.
    """

    def __init__(self, model: mujoco.MjModel, root: int):
        if model.body_parentid[root] != 0:
            raise ValueError("the root body must be a child of the world")
        parent = [int(p) for p in model.body_parentid]
        bodies = [b for b in range(1, model.nbody) if self._ancestor(parent, b, root)]
        subtree_mass = {b: sum(model.body_mass[c] for c in bodies if self._ancestor(parent, c, b))
                        for b in bodies}
        nq = model.nq
        phi = np.zeros(model.nbody)
        rows = np.zeros((model.nbody, nq))
        hinged = [False] * model.nbody
        slide = np.zeros(nq)
        hinge_type, slide_type = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
        for b in bodies:
            w0, wx, wy, wz = model.body_quat[b]
            if abs(wx) > 1e-12 or abs(wz) > 1e-12:
                raise ValueError(f"body {b} is turned about an axis other than y")
            p = parent[b]
            phi[b], rows[b], hinged[b] = phi[p] + 2 * math.atan2(wy, w0), rows[p], hinged[p]
            rows[b] = rows[b].copy()
            for j in np.flatnonzero(model.jnt_bodyid == b):
                adr, axis = int(model.jnt_qposadr[j]), model.jnt_axis[j]
                if int(model.jnt_type[j]) == hinge_type:
                    if abs(axis[0]) > 1e-12 or abs(axis[2]) > 1e-12 or np.any(model.jnt_pos[j]):
                        raise ValueError(f"joint {j} is not a hinge about y at its body's origin")
                    sign = float(np.sign(axis[1]))
                    rows[b, adr] += sign
                    phi[b] -= sign * model.qpos0[adr]
                    hinged[b] = True
                elif int(model.jnt_type[j]) == slide_type:
                    if hinged[b]:
                        raise ValueError(f"slide joint {j} sits below a hinge")
                    slide[adr] += subtree_mass[b] * (math.cos(phi[b]) * axis[0] + math.sin(phi[b]) * axis[2])
                else:
                    raise ValueError(f"joint {j} is neither a hinge nor a slide")
        weight = np.zeros((model.nbody, 2))
        for b in bodies:
            weight[b] += model.body_mass[b] * model.body_ipos[b][[0, 2]]
            if parent[b] != 0:
                weight[parent[b]] += subtree_mass[b] * model.body_pos[b][[0, 2]]
        moving = [b for b in bodies if rows[b].any()]
        total = subtree_mass[root]
        self.phi = torch.as_tensor(phi[moving])
        self.rows = torch.as_tensor(rows[moving].T.copy())
        self.slide = torch.as_tensor(slide / total)
        self.wx = torch.as_tensor(weight[moving, 0] / total)
        self.wz = torch.as_tensor(weight[moving, 1] / total)

    @staticmethod
    def _ancestor(parent: list[int], b: int, a: int) -> bool:
        while b != 0 and b != a:
            b = parent[b]
        return b == a

    def __call__(self, qpos: torch.Tensor, qvel: torch.Tensor) -> torch.Tensor:
        """Speed ``[...]`` for ``qpos`` and ``qvel`` of shape ``[..., nq]``."""
        opts = dict(dtype=qpos.dtype, device=qpos.device)
        rows = self.rows.to(**opts)
        pitch = self.phi.to(**opts) + qpos @ rows
        rate = qvel @ rows
        spin = pitch.cos() * self.wz.to(**opts) - pitch.sin() * self.wx.to(**opts)
        return qvel @ self.slide.to(**opts) + (spin * rate).sum(-1)


@functools.lru_cache(maxsize=1)
def _cheetah_speed() -> PlanarComSpeed:
    from dm_control.suite import cheetah

    xml, assets = cheetah.get_model_and_assets()
    model = mujoco.MjModel.from_xml_string(xml, assets)
    return PlanarComSpeed(model, model.body("torso").id)


def dmc_cheetah_speed(obs: torch.Tensor) -> torch.Tensor:
    """The ``torso_subtreelinvel`` sensor's x (the cheetah's centre-of-mass speed).

    Computed from ``obs = [qpos[1:], qvel]`` by the kinematics of
    dm_control's cheetah model (:class:`PlanarComSpeed`); the missing
    ``rootx`` does not change it.
    """
    qpos = torch.cat([torch.zeros_like(obs[..., :1]), obs[..., :8]], dim=-1)
    return _cheetah_speed()(qpos, obs[..., 8:17])


def dmc_cheetah_run_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """dm_control ``cheetah-run``: ``tol(speed, (10, inf), margin=10, linear)``.

    That is ``clip(speed / 10, 0, 1)`` with ``speed`` from :func:`dmc_cheetah_speed`.
    """
    speed = dmc_cheetah_speed(next_obs)
    return tolerance(speed, bounds=(DMC_RUN_SPEED, math.inf), margin=DMC_RUN_SPEED,
                     value_at_margin=0, sigmoid="linear")


def dmc_cheetah_preproc(obs: torch.Tensor) -> torch.Tensor:
    """Model features ``[rootz, sin rooty, cos rooty, joints, qvel]`` (18)."""
    angle = obs[..., 1:2]
    return torch.cat([obs[..., :1], angle.sin(), angle.cos(), obs[..., 2:]], dim=-1)


register_task(
    Task(
        name="dmc_cheetah_run",
        make_base_env=functools.partial(_make_dmc, "cheetah", "run", ["position", "velocity"]),
        obs_dim=17,
        action_dim=6,
        reward_fn=dmc_cheetah_run_reward,
        obs_preproc=dmc_cheetah_preproc,
        action_low=-1.0,
        action_high=1.0,
        description="dm_control cheetah-run, obs [qpos[1:], qvel], 1000 steps, dt 0.01",
        presets={"cpu": _hc.CPU_PRESET, "paper": _hc.PAPER_PRESET, "icem_cpu": _hc.ICEM_CPU_PRESET,
                 "icem_clamp": _hc.ICEM_CLAMP_PRESET,
                 "icem_clamp_pitch": _hc.ICEM_CLAMP_PRESET.replace(unclamped_dims=(1,))},  # rooty is obs[1] here
    )
)
