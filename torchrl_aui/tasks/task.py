"""The task abstraction: everything PETS needs to know about an environment.

A :class:`Task` bundles an environment factory with the planner's batched
reward function, the model's input/target processing, and named presets of
hyper-parameters. Tasks live in a registry; users add their own with
:func:`register_task` without touching the library.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Callable

import torch
from torchrl.envs import Compose, DoubleToFloat, EnvBase, StepCounter, TransformedEnv

from ..processing import add_delta, delta_target, identity

__all__ = [
    "PETS_DECAYS_3X500",
    "PETS_DECAYS_3X200",
    "PETS_DECAYS_4X200",
    "DECAYS_3X200",
    "PLANNERS",
    "PLANNER_FIELDS",
    "Preset",
    "Task",
    "register_task",
    "get_task",
    "list_tasks",
    "make_env",
    "env_episode_length",
    "check_task_horizon",
]


# Per-layer weight decays of the PETS configs (hidden layers x width; one value per linear layer).
PETS_DECAYS_3X500 = (1e-4, 2.5e-4, 2.5e-4, 5e-4)  # Cartpole
PETS_DECAYS_3X200 = (2.5e-4, 5e-4, 5e-4, 7.5e-4)  # Pusher
PETS_DECAYS_4X200 = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)  # Reacher, HalfCheetah
DECAYS_3X200 = (2.5e-5, 5e-5, 7.5e-5, 1e-4)  # the 4x200 decays for a 3x200 cpu-sized net


PLANNERS = ("cem", "icem")
"""The values of :attr:`Preset.planner`."""

PLANNER_FIELDS = ("plan_horizon", "population", "elites", "iterations", "alpha", "particles", "planner", "decay",
                  "keep_elites", "noise_beta", "execute_best")
"""The preset fields that ``planner`` overrides may change: the sizes, and the planner (``planner=icem``) with
iCEM's options (see :class:`~torchrl_aui.tasks.Preset`)."""

_INTEGER_FIELDS = {"task_horizon": 1, "plan_horizon": 1, "population": 1, "elites": 1, "iterations": 1,
                   "particles": 1, "ensemble_size": 1, "hidden": 1, "num_layers": 1, "epochs": 0,
                   "batch_size": 1, "online_episodes": 0}


@dataclass(frozen=True)
class Preset:
    """Hyper-parameters of one PETS configuration of a task.

    Sizes follow the PETS paper's names: ``population`` candidates per CEM
    iteration, ``elites`` kept, ``iterations`` CEM iterations, ``alpha`` the
    CEM momentum, ``particles`` TS-inf particles per candidate, an ensemble of
    ``ensemble_size`` MLPs with ``num_layers`` hidden layers of ``hidden``
    units, one weight decay per linear layer (``num_layers + 1`` values).

    ``task_horizon`` is the number of env steps of one training episode: the
    online trainer collects one batch of ``task_horizon`` steps per
    iteration (one ``metrics.csv`` row), resetting the env before it, and
    sizes its replay buffer by it; the Experiment I scripts roll episodes of
    that length. It must not exceed the env's own episode length (its
    ``TimeLimit``/``StepCounter`` limit or dm_control's step limit):
    :func:`check_task_horizon`, called by the trainer, raises otherwise,
    because one row would then span several env episodes. A shorter
    ``task_horizon`` is allowed and cuts every episode after that many
    steps. An env that terminates early (``gym_invertedpendulum``) is reset
    within the batch, so its row then holds several short episodes.
    ``plan_horizon`` is the planner's look-ahead ``H``.

    ``state_margin`` (``None``: off) makes the model clamp its predicted
    means to the training states' range widened by that fraction of it
    (:class:`~torchrl_aui.models.ProbabilisticEnsemble`), but for the
    observation entries in ``unclamped_dims`` (one index or several, e.g.
    ``--set unclamped_dims=2``).

    ``planner`` picks the planner that :func:`~torchrl_aui.factory.make_planner`
    builds: ``"cem"`` (:class:`~torchrl_aui.planners.CEMPlanner`) or
    ``"icem"`` (:class:`~torchrl_aui.planners.ICEMPlanner`, which also reads
    ``decay``, ``keep_elites``, ``noise_beta`` and ``execute_best``, defaults
    from the iCEM paper; CEM ignores them). They are flat fields, like the
    CEM sizes, so that ``--set planner=icem,decay=1.25`` and a checkpoint's
    preset record need nothing new.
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
    planner: str = "cem"
    decay: float = 1.25
    keep_elites: float = 0.3
    noise_beta: float = 2.0
    execute_best: bool = False
    state_margin: float | None = None
    unclamped_dims: tuple[int, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "weight_decays", tuple(self.weight_decays))
        for name, least in _INTEGER_FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
                raise ValueError(f"Preset: {name} must be an integer >= {least}, got {value!r}")
        if self.elites > self.population:
            raise ValueError(
                f"elites must be in [1, population={self.population}], got {self.elites}"
            )
        for name, low, high in (("alpha", 0.0, 1.0), ("lr", 0.0, math.inf), ("holdout_ratio", 0.0, 1.0)):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and low <= value < high
            if not ok or (name == "lr" and value == 0):
                rule = "a finite number > 0" if name == "lr" else f"in [{low:g}, {high:g})"
                raise ValueError(f"Preset: {name} must be {rule}, got {value!r}")
        self._check_planner_fields()
        margin = self.state_margin
        if margin is not None and (isinstance(margin, bool) or not isinstance(margin, numbers.Real)
                                   or not 0 <= margin < math.inf):
            raise ValueError(f"Preset: state_margin must be None or a finite number >= 0, got {margin!r}")
        dims = self.unclamped_dims
        dims = (dims,) if isinstance(dims, numbers.Integral) and not isinstance(dims, bool) else tuple(dims)
        if any(isinstance(d, bool) or not isinstance(d, numbers.Integral) or d < 0 for d in dims):
            raise ValueError(f"Preset: unclamped_dims must be observation indices >= 0, got {self.unclamped_dims!r}")
        if dims and margin is None:
            raise ValueError(f"Preset: unclamped_dims {dims!r} needs state_margin (without it nothing is clamped)")
        object.__setattr__(self, "unclamped_dims", dims)
        if len(self.weight_decays) != self.num_layers + 1:
            raise ValueError(
                f"weight_decays needs num_layers + 1 = {self.num_layers + 1} values "
                f"(one per linear layer), got {len(self.weight_decays)}"
            )

    def _check_planner_fields(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"Preset: planner must be one of {list(PLANNERS)}, got {self.planner!r}")
        for name, low, high in (("decay", 1.0, math.inf), ("keep_elites", 0.0, 1.0), ("noise_beta", 0.0, math.inf)):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and low <= value <= high
            if not ok or not math.isfinite(value):
                rule = f"a finite number >= {low:g}" if high == math.inf else f"in [{low:g}, {high:g}]"
                raise ValueError(f"Preset: {name} must be {rule}, got {value!r}")
        if not isinstance(self.execute_best, bool):
            raise ValueError(f"Preset: execute_best must be True or False, got {self.execute_best!r}")

    def replace(self, **changes) -> "Preset":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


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
        for name in ("obs_dim", "action_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"task {self.name!r}: {name} must be an integer >= 1, got {value!r}")
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError(
                f"task {self.name!r}: give both action_low and action_high, or neither (then both are "
                f"read from the env), got action_low={self.action_low!r}, action_high={self.action_high!r}"
            )
        if self.action_low is not None:
            low = self._bound("action_low", self.action_low)
            high = self._bound("action_high", self.action_high)
            _check_bounds(f"task {self.name!r}", low, high)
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

    def _bound(self, name: str, value) -> torch.Tensor:
        """``value`` (a number or ``action_dim`` numbers) as an ``[A]`` tensor; raises naming the field."""
        try:
            t = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"task {self.name!r}: {name} must be a number or a sequence of "
                             f"{self.action_dim} numbers, got {value!r}") from None
        if t.dim() > 1 or (t.dim() == 1 and t.shape[0] != self.action_dim):
            raise ValueError(f"task {self.name!r}: {name} must be a number or a sequence of "
                             f"action_dim={self.action_dim} numbers, got shape {tuple(t.shape)}: {value!r}")
        return t.expand(self.action_dim)

    def action_bounds(self, env: EnvBase | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper action bounds as ``[A]`` float tensors.

        Bounds read from the env (``action_low``/``action_high`` None) are
        checked like the task's own: finite, of ``action_dim`` values,
        ``low < high``.
        """
        if self.action_low is None:
            env = env if env is not None else make_env(self)
            space = getattr(env.action_spec, "space", None)
            if not hasattr(space, "low"):
                raise ValueError(f"task {self.name!r}: the env's action spec "
                                 f"({type(env.action_spec).__name__}) has no bounds; set action_low "
                                 f"and action_high on the task")
            low, high = space.low.float().clone(), space.high.float().clone()
            _check_bounds(f"task {self.name!r} (bounds read from the env's action spec)", low, high)
            return low, high
        low = self._bound("action_low", self.action_low).float()
        high = self._bound("action_high", self.action_high).float()
        return low.clone(), high.clone()


def _check_bounds(owner: str, low: torch.Tensor, high: torch.Tensor) -> None:
    for name, t in (("action_low", low), ("action_high", high)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{owner}: {name} must be finite, got {t.tolist()}")
    bad = (low >= high).nonzero().flatten().tolist()
    if bad:
        raise ValueError(
            f"{owner}: action_low must be < action_high in every dimension, but not in {bad}: "
            f"action_low={low.tolist()}, action_high={high.tolist()}"
        )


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


def env_episode_length(env: EnvBase) -> int | None:
    """The env's own episode length in steps, where it can be read (else ``None``).

    It is the smallest of: the ``max_steps`` of a TorchRL ``StepCounter``
    transform, a gymnasium env's ``TimeLimit`` (its ``max_episode_steps``),
    and dm_control's step limit.
    """
    limits = []
    if isinstance(env, TransformedEnv):
        transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
        limits += [int(t.max_steps) for t in transforms if isinstance(t, StepCounter) and t.max_steps is not None]
        env = env.base_env
    inner = getattr(env, "_env", None)
    steps = getattr(getattr(inner, "spec", None), "max_episode_steps", None)
    if isinstance(steps, numbers.Integral):
        limits.append(int(steps))
    wrapped = inner
    for _ in range(32):  # gymnasium wrappers, outermost first
        if wrapped is None:
            break
        steps = getattr(wrapped, "_max_episode_steps", None)
        if isinstance(steps, numbers.Integral):
            limits.append(int(steps))
        wrapped = getattr(wrapped, "env", None)
    step_limit = getattr(inner, "_step_limit", None)
    if isinstance(step_limit, numbers.Real) and math.isfinite(step_limit):
        limits.append(int(round(step_limit)))
    return min(limits) if limits else None


def check_task_horizon(task: Task, preset: Preset, env: EnvBase) -> None:
    """Raises unless ``preset.task_horizon`` fits in the env's own episode length (see :class:`Preset`)."""
    limit = env_episode_length(env)
    if limit is not None and preset.task_horizon > limit:
        raise ValueError(
            f"task {task.name!r}: task_horizon={preset.task_horizon} is longer than the env's episode "
            f"length ({limit} steps), so one training episode would span several env episodes; "
            f"set task_horizon <= {limit} (Preset.replace(task_horizon={limit})) or lengthen the env's "
            f"episodes"
        )
