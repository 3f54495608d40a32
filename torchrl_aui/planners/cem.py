"""Warm-started CEM over a fused TS-inf rollout (the PETS planner)."""
from __future__ import annotations

import time
import warnings

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules.planners import MPCPlannerBase

from .. import keys as K
from .imagine import imagine
from .model_env import EnsembleModelEnv

__all__ = ["CEMPlanner"]


def check_finite_observation(obs: torch.Tensor, batch: torch.Size, key, owner: str,
                             rows: torch.Tensor | None = None) -> None:
    """Raises a ``ValueError`` naming the first row to plan from whose observation is not finite.

    ``obs`` is ``[prod(batch), O]``; ``rows`` (flat indices) restricts the
    check to the rows that are planned, and the error still names the row's
    index in ``batch``.
    """
    planned = obs if rows is None else obs[rows]
    bad = (~torch.isfinite(planned).all(-1)).nonzero().squeeze(-1)
    if not len(bad):
        return
    first = int(bad[0]) if rows is None else int(rows[bad[0]])
    index = tuple(int(i) for i in torch.unravel_index(torch.tensor(first), batch)) if batch else ()
    where = f" in row {index[0] if len(index) == 1 else index}" if index else ""
    raise ValueError(
        f"{owner}: {key!r} is not finite{where} ({len(bad)} of {len(planned)} rows planned): "
        f"{obs[first].tolist()}; the env returned NaN or inf, which cannot be planned from"
    )


def _check_bounds(low: torch.Tensor, high: torch.Tensor) -> None:
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(f"CEMPlanner needs finite action bounds, got low={low.tolist()}, high={high.tolist()}")
    if not (low < high).all():
        raise ValueError(
            f"CEMPlanner needs action_low < action_high in every dimension, got low={low.tolist()}, "
            f"high={high.tolist()}"
        )


class CEMPlanner(MPCPlannerBase):
    """PETS' cross-entropy-method MPC planner over a probabilistic ensemble.

    Each call optimises an ``H``-step action sequence for every batch row:
    ``iterations`` rounds of sampling ``population`` candidates from a
    truncated normal (two std, variance capped by the squared half-distance to
    the action bounds), scoring them by the particle-mean return of a fused
    TS-inf rollout, and moving mean and variance towards the ``elites`` with
    momentum ``alpha`` (``new = alpha * old + (1 - alpha) * elites``). The
    first call after a reset starts from the bounds' midpoint; later calls
    start from the previous plan shifted by the steps executed since it was
    made (``plan.step + 1``), padded with the midpoint.

    Besides ``"action"`` (the plan's first step), it writes the whole plan and
    one more rollout of it with ``particles`` particles: the imagined state
    and reward distributions that the replanning gates read (keys in
    :mod:`torchrl_aui.keys`). Rows in a batch are planned independently.

    ``in_keys`` lists only the observation, the one required input; the
    warm-start entries (``is_init`` and the stored plan and step) are read
    when present, so a wrapper that selects inputs must keep them (as
    :class:`~torchrl_aui.gated.GatedPlanner` does).

    Non-finite values: a particle whose imagined return is NaN or inf (a
    diverging or NaN-poisoned ensemble member, a reward that is not finite)
    is left out of its candidate's mean return (see
    :func:`~torchrl_aui.planners.imagine`), so one bad member of five leaves
    planning to the other four; a candidate none of whose particles is
    finite ranks last. The first time this happens the planner warns once
    (``RuntimeWarning``), and :attr:`counters` counts both. A non-finite
    observation cannot be planned from: it raises a ``ValueError`` naming the
    key and the row.

    Args:
        env: an :class:`~torchrl_aui.planners.EnsembleModelEnv` (its ensemble,
            reward, particles and action bounds are used).
        planning_horizon: ``H``.
        population, elites, iterations, alpha: CEM sizes.
        warm_start: shift the previous plan instead of cold-starting.
        device: moves ``env`` (in place: its specs and ensemble) there.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv
        >>> model = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden=8, num_layers=1)
        >>> reward = lambda o, a, n: -n.square().sum(-1)
        >>> env = EnsembleModelEnv(model, reward, -torch.ones(2), torch.ones(2), particles=2)
        >>> planner = CEMPlanner(env, planning_horizon=5, population=16, elites=4, iterations=2)
        >>> td = planner(TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> td["action"].shape, td["plan", "action"].shape, td["plan", "obs", "loc"].shape
        (torch.Size([4, 2]), torch.Size([4, 5, 2]), torch.Size([4, 5, 3]))
    """

    def __init__(
        self,
        env: EnsembleModelEnv,
        planning_horizon: int,
        population: int = 100,
        elites: int = 10,
        iterations: int = 3,
        alpha: float = 0.1,
        *,
        warm_start: bool = True,
        action_key: NestedKey = K.ACTION,
        device=None,
    ):
        if not isinstance(env, EnsembleModelEnv):
            raise TypeError(f"CEMPlanner needs an EnsembleModelEnv, got {type(env).__name__}")
        if planning_horizon < 1:
            raise ValueError(f"planning_horizon must be >= 1, got {planning_horizon}")
        if population < 1 or iterations < 1:
            raise ValueError("population and iterations must be >= 1")
        if not 0 < elites <= population:
            raise ValueError(f"elites ({elites}) must be in [1, population={population}]")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        _check_bounds(env.action_spec.space.low, env.action_spec.space.high)
        if device is not None:
            env = env.to(device)  # moves the specs (action bounds) with the ensemble
        super().__init__(env, action_key=action_key)
        self.horizon = planning_horizon
        self.population = population
        self.elites = elites
        self.iterations = iterations
        self.alpha = alpha
        self.warm_start = warm_start
        self._keys = {
            "observation": K.OBSERVATION,
            "is_init": K.IS_INIT,
            "plan_action": K.PLAN_ACTION,
            "plan_step": K.PLAN_STEP,
            "obs_loc": K.PLAN_OBS_LOC,
            "obs_scale": K.PLAN_OBS_SCALE,
            "obs_epistemic": K.PLAN_OBS_EPISTEMIC,
            "obs_aleatoric": K.PLAN_OBS_ALEATORIC,
            "obs_model_scale": K.PLAN_OBS_MODEL_SCALE,
            "reward_loc": K.PLAN_REWARD_LOC,
            "reward_scale": K.PLAN_REWARD_SCALE,
        }
        self._update_io_keys()
        self.reset_counters()
        self._warned_nonfinite = False

    # ------------------------------------------------------------------ keys
    def set_keys(self, **kwargs) -> "CEMPlanner":
        """Renames the keys read and written (names as in :attr:`keys`)."""
        for name, key in kwargs.items():
            if name not in self._keys:
                raise KeyError(f"unknown key name {name!r}; valid names: {sorted(self._keys)}")
            self._keys[name] = key
        self._update_io_keys()
        return self

    @property
    def keys(self) -> dict[str, NestedKey]:
        return dict(self._keys)

    def _update_io_keys(self):
        self.in_keys = [self._keys["observation"]]
        self.out_keys = [self.action_key] + [
            self._keys[k]
            for k in ("plan_action", "plan_step", "obs_loc", "obs_scale", "obs_epistemic",
                      "obs_aleatoric", "obs_model_scale", "reward_loc", "reward_scale")
        ]

    # ------------------------------------------------------------ components
    @property
    def model(self):
        return self.env.model

    @property
    def particles(self) -> int:
        return self.env.particles

    @property
    def action_low(self) -> torch.Tensor:
        return self.action_spec.space.low

    @property
    def action_high(self) -> torch.Tensor:
        return self.action_spec.space.high

    def reset_counters(self) -> None:
        """Zeroes :attr:`counters`.

        They are ``plan_calls``, ``plan_rows`` (rows planned),
        ``model_rows`` (ensemble forward rows), ``plan_time`` (seconds), and,
        summed over every CEM iteration's candidates, ``nonfinite_particles``
        (particles with a NaN or inf imagined return, left out of their
        candidate's mean) and ``nonfinite`` (candidates all of whose
        particles were, ranked last).
        """
        self.counters = {"plan_calls": 0, "plan_rows": 0, "model_rows": 0, "plan_time": 0.0, "nonfinite": 0,
                         "nonfinite_particles": 0}

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer carrying the plan and its imagined statistics between steps.

        Append it (and an ``InitTracker``) to the env so that the warm start,
        and the gated planner's cache, survive ``step_mdp`` in collectors.
        """
        H, A, O = self.horizon, self.model.action_dim, self.model.obs_dim
        shapes = {
            "plan_action": (H, A), "obs_loc": (H, O), "obs_scale": (H, O),
            "obs_epistemic": (H, O), "obs_aleatoric": (H, O), "obs_model_scale": (H, O),
            "reward_loc": (H, 1), "reward_scale": (H, 1),
        }
        specs = {self._keys[k]: Unbounded(shape=s) for k, s in shapes.items()}
        specs[self._keys["plan_step"]] = Unbounded(shape=(1,), dtype=torch.int64)
        return TensorDictPrimer(specs, expand_specs=True)

    # -------------------------------------------------------------- planning
    def _initial_mean(self, td: TensorDictBase, n: int) -> torch.Tensor:
        H = self.horizon
        mid = ((self.action_low + self.action_high) / 2).expand(n, H, -1)
        prev = td.get(self._keys["plan_action"], None) if self.warm_start else None
        if prev is None:
            return mid.clone()
        prev = prev.reshape(n, -1, mid.shape[-1])
        if prev.shape[1] != H:
            return mid.clone()
        step = td.get(self._keys["plan_step"], None)
        shift = torch.ones(n, 1, dtype=torch.long, device=mid.device)
        if step is not None:
            shift = step.reshape(n, 1).long() + 1
        idx = torch.arange(H, device=mid.device).unsqueeze(0) + shift  # [n, H]
        valid = (idx < H).unsqueeze(-1)
        shifted = prev.gather(1, idx.clamp(max=H - 1).unsqueeze(-1).expand_as(prev))
        mean = torch.where(valid, shifted, mid)
        is_init = td.get(self._keys["is_init"], None)
        if is_init is not None:
            mean = torch.where(is_init.reshape(n, 1, 1), mid, mean)
        return mean

    def optimise(self, obs: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Runs CEM from ``mean [N, H, A]`` for start states ``obs [N, O]``; returns the final mean."""
        low, high = self.action_low, self.action_high
        var = ((high - low) ** 2 / 16).expand_as(mean).clone()
        n, H, A = mean.shape
        model, reward_fn, P = self.model, self.env.reward_fn, self.particles
        term = self.env.termination_fn
        noise = mean.new_empty(n, self.population, H, A)
        for _ in range(self.iterations):
            cap = torch.minimum((mean - low) / 2, (high - mean) / 2).square()
            std = torch.minimum(cap, var).sqrt()
            torch.nn.init.trunc_normal_(noise, 0.0, 1.0, -2.0, 2.0)
            samples = mean.unsqueeze(1) + std.unsqueeze(1) * noise
            result = imagine(model, reward_fn, obs, samples, P, termination_fn=term)
            if result.num_nonfinite_particles:
                self._count_nonfinite(result)
            idx = result.returns.topk(self.elites, dim=1).indices
            elite = samples.gather(1, idx.view(n, -1, 1, 1).expand(n, self.elites, H, A))
            mean = self.alpha * mean + (1 - self.alpha) * elite.mean(1)
            var = self.alpha * var + (1 - self.alpha) * elite.var(1, unbiased=False)
        self.counters["model_rows"] += self.iterations * n * self.population * P * H
        return mean

    def _count_nonfinite(self, result) -> None:
        self.counters["nonfinite"] += result.num_nonfinite
        self.counters["nonfinite_particles"] += result.num_nonfinite_particles
        if self._warned_nonfinite:
            return
        self._warned_nonfinite = True
        by_member = result.nonfinite_by_member.tolist()
        total = result.returns.numel() * self.particles
        warnings.warn(
            f"CEMPlanner: {result.num_nonfinite_particles} of {total} imagined particles have a NaN or "
            f"inf return (per ensemble member: {by_member}); they are left out of their candidates' "
            f"mean return and {result.num_nonfinite} candidates without a finite particle rank last. "
            f"Counted in planner.counters['nonfinite_particles'] and ['nonfinite']; this planner "
            f"warns only once.",
            RuntimeWarning, stacklevel=2,
        )

    @torch.no_grad()
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        return self._plan(td)[:, 0].reshape(*td.batch_size, -1)

    def _plan(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(self._keys["observation"])
        O = self.model.obs_dim
        if obs.shape[-1] != O or obs.shape[:-1] != td.batch_size:
            raise ValueError(
                f"CEMPlanner expects {self._keys['observation']!r} of shape [*batch, {O}] "
                f"with batch {tuple(td.batch_size)}, got {tuple(obs.shape)}"
            )
        n = td.numel()
        obs = obs.reshape(n, O).to(self.action_low)
        self._check_finite(obs, td.batch_size)
        return self.optimise(obs, self._initial_mean(td, n))

    def _check_finite(self, obs: torch.Tensor, batch: torch.Size) -> None:
        check_finite_observation(obs, batch, self._keys["observation"], type(self).__name__)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        start = time.perf_counter()
        plan = self._plan(tensordict)
        batch = tensordict.batch_size
        n = plan.shape[0]
        self.write_imagination(tensordict, tensordict.get(self._keys["observation"]).reshape(n, -1).to(plan), plan)
        H, A = plan.shape[1:]
        tensordict.set(self._keys["plan_action"], plan.reshape(*batch, H, A))
        tensordict.set(
            self._keys["plan_step"], torch.zeros(*batch, 1, dtype=torch.long, device=plan.device)
        )
        tensordict.set(self.action_key, self.action_spec.project(plan[:, 0]).reshape(*batch, A))
        self.counters["plan_calls"] += 1
        self.counters["plan_rows"] += n
        self.counters["plan_time"] += time.perf_counter() - start
        return tensordict

    def write_imagination(self, td: TensorDictBase, obs: torch.Tensor, plan: torch.Tensor) -> None:
        """Rolls ``plan [N, H, A]`` out from ``obs [N, O]`` once and writes its statistics to ``td``."""
        batch = td.batch_size
        im = imagine(self.model, self.env.reward_fn, obs, plan.unsqueeze(1), self.particles,
                     termination_fn=self.env.termination_fn, stats=True)
        self.counters["model_rows"] += plan.shape[0] * self.particles * plan.shape[1]
        H = plan.shape[1]
        for name, value in (("obs_loc", im.obs_loc), ("obs_scale", im.obs_var),
                            ("obs_epistemic", im.obs_epistemic), ("obs_aleatoric", im.obs_aleatoric),
                            ("obs_model_scale", im.obs_model_var)):
            value = value[:, 0] if name == "obs_loc" else value[:, 0].sqrt()
            td.set(self._keys[name], value.reshape(*batch, H, -1))
        td.set(self._keys["reward_loc"], im.reward_loc[:, 0].reshape(*batch, H, 1))
        td.set(self._keys["reward_scale"], im.reward_var[:, 0].sqrt().reshape(*batch, H, 1))
