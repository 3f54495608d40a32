"""The task abstraction: everything PETS needs to know about an environment.

A :class:`Task` bundles an environment factory with the planner's batched
reward function, the model's input/target processing, and named presets of
hyper-parameters. Tasks live in a registry; users add their own with
:func:`register_task` without touching the library.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import torch
from torchrl.envs import DoubleToFloat, EnvBase, TransformedEnv

__all__ = [
    "PETS_DECAYS_3X500",
    "PETS_DECAYS_3X200",
    "PETS_DECAYS_4X200",
    "DECAYS_3X200",
    "Preset",
    "Task",
    "register_task",
    "get_task",
    "list_tasks",
    "make_env",
]


# Per-layer weight decays of the PETS configs (hidden layers x width; one value per linear layer).
PETS_DECAYS_3X500 = (1e-4, 2.5e-4, 2.5e-4, 5e-4)  # Cartpole
PETS_DECAYS_3X200 = (2.5e-4, 5e-4, 5e-4, 7.5e-4)  # Pusher
PETS_DECAYS_4X200 = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)  # Reacher, HalfCheetah
DECAYS_3X200 = (2.5e-5, 5e-5, 7.5e-5, 1e-4)  # the 4x200 decays for a 3x200 cpu-sized net


@dataclass(frozen=True)
class Preset:
    """Hyper-parameters of one PETS configuration of a task.

    Sizes follow the PETS paper's names: ``population`` candidates per CEM
    iteration, ``elites`` kept, ``iterations`` CEM iterations, ``alpha`` the
    CEM momentum, ``particles`` TS-inf particles per candidate, an ensemble of
    ``ensemble_size`` MLPs with ``num_layers`` hidden layers of ``hidden``
    units, one weight decay per linear layer (``num_layers + 1`` values).
    """

    task_horizon: int
    plan_horizon: int
    population: int
    elites: int
    iterations: int = 5
    alpha: float = 0.1
    particles: int = 20
    ensemble_size: int = 5
    hidden: int = 200
    num_layers: int = 4
    weight_decays: tuple[float, ...] = PETS_DECAYS_4X200
    lr: float = 1e-3
    epochs: int = 5
    batch_size: int = 32
    holdout_ratio: float = 0.1
    online_episodes: int = 15

    def __post_init__(self):
        if self.plan_horizon < 1:
            raise ValueError(f"plan_horizon must be >= 1, got {self.plan_horizon}")
        if self.task_horizon < 1:
            raise ValueError(f"task_horizon must be >= 1, got {self.task_horizon}")
        if not 0 < self.elites <= self.population:
            raise ValueError(
                f"elites must be in [1, population={self.population}], got {self.elites}"
            )
        if len(self.weight_decays) != self.num_layers + 1:
            raise ValueError(
                f"weight_decays needs num_layers + 1 = {self.num_layers + 1} values "
                f"(one per linear layer), got {len(self.weight_decays)}"
            )

    def replace(self, **changes) -> "Preset":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def delta_target(obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Default training target: the state delta."""
    return next_obs - obs


def add_delta(obs: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """Default post-processing: next state = state + predicted delta."""
    return obs + pred


def identity(obs: torch.Tensor) -> torch.Tensor:
    """Default pre-processing: the observation itself."""
    return obs


@dataclass
class Task:
    """A named environment plus what the model and planner need to know of it.

    Args:
        name: registry name.
        make_base_env: ``f(**kwargs) -> EnvBase`` building the TorchRL env; its
            observation must be a float ``"observation"`` vector (float64 is
            cast by :func:`make_env`).
        obs_dim, action_dim: sizes of ``"observation"`` and ``"action"``.
        reward_fn: batched ``r(obs, action, next_obs) -> [...]`` (no trailing
            singleton) that must equal the env's reward.
        presets: named :class:`Preset` s, at least ``"cpu"``.
        obs_preproc: ``obs -> model input features`` (action is appended).
        obs_postproc: ``(obs, prediction) -> next_obs``. Must be ``obs * m +
            prediction`` for a constant mask ``m`` so that the predicted
            variance is the next state's variance.
        targ_proc: ``(obs, next_obs) -> training target``.
        termination_fn: optional batched ``done(obs, action, next_obs) -> bool``
            used by the planner to stop accumulating reward.
        action_low, action_high: action bounds (read from the env when None).
    """

    name: str
    make_base_env: Callable[..., EnvBase]
    obs_dim: int
    action_dim: int
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
    presets: dict[str, Preset]
    obs_preproc: Callable[[torch.Tensor], torch.Tensor] = identity
    obs_postproc: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = add_delta
    targ_proc: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] = delta_target
    termination_fn: Callable | None = None
    action_low: float | tuple | None = None
    action_high: float | tuple | None = None
    description: str = ""
    model_in_dim: int = field(init=False)

    def __post_init__(self):
        if "cpu" not in self.presets:
            raise ValueError(f"task {self.name!r} needs a 'cpu' preset")
        with torch.no_grad():
            feat = self.obs_preproc(torch.zeros(2, self.obs_dim))
        if feat.shape[:-1] != (2,):
            raise ValueError(
                f"obs_preproc of task {self.name!r} must keep the batch dims, "
                f"got {tuple(feat.shape)} for input (2, {self.obs_dim})"
            )
        self.model_in_dim = feat.shape[-1] + self.action_dim

    def preset(self, name: str = "cpu") -> Preset:
        """The named preset; unknown names list the known ones."""
        try:
            return self.presets[name]
        except KeyError:
            raise KeyError(
                f"unknown preset {name!r} for task {self.name!r}; "
                f"known presets: {sorted(self.presets)}"
            ) from None

    def action_bounds(self, env: EnvBase | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper action bounds as ``[A]`` float tensors."""
        if self.action_low is None or self.action_high is None:
            env = env if env is not None else make_env(self)
            spec = env.action_spec
            return spec.space.low.float().clone(), spec.space.high.float().clone()
        low = torch.as_tensor(self.action_low, dtype=torch.float32).expand(self.action_dim)
        high = torch.as_tensor(self.action_high, dtype=torch.float32).expand(self.action_dim)
        return low.clone(), high.clone()


_REGISTRY: dict[str, Task] = {}


def register_task(task: Task, *, overwrite: bool = False) -> Task:
    """Adds ``task`` to the registry under ``task.name``."""
    if task.name in _REGISTRY and not overwrite:
        raise ValueError(f"a task named {task.name!r} is already registered")
    _REGISTRY[task.name] = task
    return task


def list_tasks() -> list[str]:
    """Names of the registered tasks."""
    return sorted(_REGISTRY)


def get_task(name: str) -> Task:
    """The registered task ``name``; unknown names list the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known tasks: {list_tasks()}") from None


def make_env(task: Task | str, *, seed: int | None = None, device="cpu", **kwargs) -> EnvBase:
    """Builds the task's TorchRL env with a float32 ``"observation"``.

    The observation size is checked against ``task.obs_dim`` so that a
    mismatched reward function fails here, not inside the planner.
    """
    task = get_task(task) if isinstance(task, str) else task
    env = task.make_base_env(device=device, **kwargs)
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if env.observation_spec["observation"].dtype == torch.float64:
        env.append_transform(DoubleToFloat())
    shape = tuple(env.observation_spec["observation"].shape[len(env.batch_size):])
    if shape != (task.obs_dim,):
        raise ValueError(
            f"task {task.name!r}: the env's observation has shape {shape} but the "
            f"task's reward function expects ({task.obs_dim},)"
        )
    ashape = tuple(env.action_spec.shape[len(env.batch_size):])
    if ashape != (task.action_dim,):
        raise ValueError(
            f"task {task.name!r}: the env's action has shape {ashape} but the task "
            f"declares ({task.action_dim},)"
        )
    if seed is not None:
        env.set_seed(seed)
    return env
