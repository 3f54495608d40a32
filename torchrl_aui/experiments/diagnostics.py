"""Model diagnostics: how far a model's open-loop prediction drifts from real transitions."""
from __future__ import annotations

from typing import Callable, Mapping

import torch
from tensordict import TensorDictBase

from ..factory import make_planner
from ..gated import GatedPlanner
from ..gates import NSkip
from ..planners import imagine
from ..tasks import Preset, Task, make_env

__all__ = ["pets_episode", "collect_pets_episodes", "open_loop_error"]


def pets_episode(task: Task, model, preset: Preset | str, seed: int, steps: int | None = None) -> TensorDictBase:
    """One real episode of PETS (replanning every step) with ``model``, env and torch seeded with ``seed``.

    ``preset`` (or the task's preset of that name) gives the planner's sizes
    and, unless ``steps`` is given, the episode's length.

    Examples:
        >>> from torchrl_aui.factory import make_model
        >>> from torchrl_aui.tasks import get_task
        >>> task = get_task("pets_cartpole")
        >>> preset = task.preset("cpu").replace(population=8, elites=2, iterations=1, particles=5, hidden=8)
        >>> pets_episode(task, make_model(task, preset), preset, seed=0, steps=3)["next", "reward"].shape
        torch.Size([3, 1])
    """
    preset = task.preset(preset) if isinstance(preset, str) else preset
    policy = GatedPlanner(make_planner(task, model, preset), NSkip(0))
    env = policy.prepare_env(make_env(task))
    env.set_seed(seed)
    torch.manual_seed(seed)
    return env.rollout(preset.task_horizon if steps is None else steps, policy=policy)


def collect_pets_episodes(task: Task, model, preset, episodes: int, *, seed0: int = 30_000,
                          log: Callable[[str], None] | None = None) -> dict[str, torch.Tensor]:
    """Real episodes of PETS (replanning every step) with ``model``: env and torch seeded ``seed0 + k``.

    Returns ``{"observation", "action", "next_observation"}``, each ``[episodes, T, .]``.
    """
    obs, act, nxt = [], [], []
    for k in range(episodes):
        td = pets_episode(task, model, preset, seed0 + k)
        obs.append(td["observation"])
        act.append(td["action"])
        nxt.append(td["next", "observation"])
        if log is not None:
            log(f"test episode {k}: reward {float(td['next', 'reward'].sum()):.1f}")
    return {"observation": torch.stack(obs), "action": torch.stack(act), "next_observation": torch.stack(nxt)}


@torch.no_grad()
def open_loop_error(model, task: Task, data: Mapping[str, torch.Tensor], horizon: int, particles: int,
                    *, seed: int = 0) -> torch.Tensor:
    """``[starts, horizon]``: ``||s_{t+k} - mean prediction||`` for ``k = 1 .. horizon`` from every start step ``t``.

    The model is rolled out open loop (TS-inf, ``particles`` particles)
    through the actions that were really executed in ``data`` (as
    :func:`collect_pets_episodes` returns it): the error a plan kept for
    ``k`` steps would make if its actions were the executed ones. Starts run
    over every episode and every ``t`` with ``horizon`` steps left.

    Examples:
        >>> import torch
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.tasks import get_task
        >>> task = get_task("pets_cartpole")
        >>> model = ProbabilisticEnsemble(task.obs_dim, task.action_dim, ensemble_size=1, hidden=8, num_layers=1)
        >>> data = {"observation": torch.zeros(1, 6, 4), "action": torch.zeros(1, 6, 1),
        ...         "next_observation": torch.zeros(1, 6, 4)}
        >>> open_loop_error(model, task, data, horizon=3, particles=1).shape
        torch.Size([4, 3])
    """
    obs, act, nxt = data["observation"], data["action"], data["next_observation"]
    episodes, steps = obs.shape[:2]
    if horizon < 1 or horizon > steps:
        raise ValueError(f"open_loop_error: horizon must be in [1, {steps}] (the episodes' length), got {horizon}")
    starts = [(e, t) for e in range(episodes) for t in range(steps - horizon + 1)]
    s0 = torch.stack([obs[e, t] for e, t in starts])
    actions = torch.stack([act[e, t:t + horizon] for e, t in starts]).unsqueeze(1)
    truth = torch.stack([nxt[e, t:t + horizon] for e, t in starts])
    torch.manual_seed(seed)
    im = imagine(model, task.reward_fn, s0, actions, particles, termination_fn=task.termination_fn, stats=True)
    return (im.obs_loc[:, 0] - truth).norm(dim=-1)
