"""What the ensemble planners share: keys, warm start, counters, the written plan and its imagination.

:class:`EnsemblePlannerBase` is the part of :class:`~torchrl_aui.planners.CEMPlanner`
and :class:`~torchrl_aui.planners.ICEMPlanner` that does not depend on how
the action sequence is searched: subclasses implement ``_search``.
"""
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
from .imagine import Imagination, imagine
from .model_env import EnsembleModelEnv

__all__ = ["EnsemblePlannerBase", "check_finite_observation"]

_READ = ("observation", "is_init", "plan_action", "plan_step")
_WRITTEN = ("plan_action", "plan_step", "obs_loc", "obs_scale", "obs_epistemic", "obs_aleatoric",
            "obs_model_scale", "reward_loc", "reward_scale")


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


def _check_bounds(owner: str, low: torch.Tensor, high: torch.Tensor) -> None:
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(f"{owner} needs finite action bounds, got low={low.tolist()}, high={high.tolist()}")
    if not (low < high).all():
        raise ValueError(
            f"{owner} needs action_low < action_high in every dimension, got low={low.tolist()}, "
            f"high={high.tolist()}"
        )


def check_sizes(owner: str, planning_horizon: int, population: int, elites: int, iterations: int,
                alpha: float) -> None:
    """Raises a ``ValueError`` on a planner size out of range (shared by the planners' constructors)."""
    if planning_horizon < 1:
        raise ValueError(f"planning_horizon must be >= 1, got {planning_horizon}")
    if population < 1 or iterations < 1:
        raise ValueError(f"{owner}: population and iterations must be >= 1")
    if not 0 < elites <= population:
        raise ValueError(f"elites ({elites}) must be in [1, population={population}]")
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"alpha must be in [0, 1), got {alpha}")


class EnsemblePlannerBase(MPCPlannerBase):
    """Base of the MPC planners over an :class:`~torchrl_aui.planners.EnsembleModelEnv`.

    It owns what every planner of this library writes and reads (the keys
    of docs/concepts.md, "Keys written by the planner"), the warm start from
    the stored plan, the counters and the final imagined rollout of the
    plan. A subclass implements ``_search``: from start states and the
    warm-started mean, the plan ``[N, H, A]`` and any extra entries to store.

    Args:
        env: an :class:`~torchrl_aui.planners.EnsembleModelEnv`.
        planning_horizon: ``H``.
        warm_start: shift the previous plan instead of cold-starting.
        action_key: where the first action goes.
        device: moves ``env`` (in place: its specs and ensemble) there.
        extra_keys: names (in :data:`torchrl_aui.keys.DEFAULT_KEYS`) of
            planner-specific entries, stored between steps like the plan.
    """

    def __init__(self, env: EnsembleModelEnv, planning_horizon: int, *, warm_start: bool = True,
                 action_key: NestedKey = K.ACTION, device=None, extra_keys: tuple[str, ...] = ()):
        owner = type(self).__name__
        if not isinstance(env, EnsembleModelEnv):
            raise TypeError(f"{owner} needs an EnsembleModelEnv, got {type(env).__name__}")
        _check_bounds(owner, env.action_spec.space.low, env.action_spec.space.high)
        if device is not None:
            env = env.to(device)  # moves the specs (action bounds) with the ensemble
        super().__init__(env, action_key=action_key)
        self.horizon = planning_horizon
        self.warm_start = warm_start
        self._extra = tuple(extra_keys)
        self._keys = K.default_keys(*_READ, *_WRITTEN, *self._extra)
        self._update_io_keys()
        self.reset_counters()
        self._warned_nonfinite = False

    # ------------------------------------------------------------------ keys
    def set_keys(self, **kwargs) -> "EnsemblePlannerBase":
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

    @property
    def state_keys(self) -> list[NestedKey]:
        """The entries of its previous call that a planning call reads back: the plan, its step, the extras.

        A caller that plans a sub-batch (:class:`~torchrl_aui.gated.GatedPlanner`)
        passes these with the observation, so the rows keep their warm start
        (iCEM its kept elites too).
        """
        return [self._keys["plan_action"], self._keys["plan_step"], *(self._keys[k] for k in self._extra)]

    def _update_io_keys(self):
        self.in_keys = list(dict.fromkeys([self._keys[k] for k in _READ] + self.state_keys))
        self.out_keys = [self.action_key] + [self._keys[k] for k in _WRITTEN + self._extra]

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
        """Zeroes ``counters``.

        They are ``plan_calls``, ``plan_rows`` (rows planned),
        ``model_rows`` (ensemble rows: particles x imagined steps, summed
        over every candidate evaluated and the final rollout of the plan),
        ``flops`` (``model_rows`` times the ensemble's
        :attr:`~torchrl_aui.models.ProbabilisticEnsemble.flops_per_row`),
        ``plan_time`` (seconds), and, summed over every iteration's
        candidates, ``nonfinite_particles`` (particles with a NaN or inf
        imagined return, left out of their candidate's mean) and
        ``nonfinite`` (candidates all of whose particles were, ranked last).
        """
        self.counters = {"plan_calls": 0, "plan_rows": 0, "model_rows": 0, "flops": 0, "plan_time": 0.0,
                         "nonfinite": 0, "nonfinite_particles": 0}

    def _count_rows(self, rows: int) -> None:
        self.counters["model_rows"] += rows
        self.counters["flops"] += rows * self.model.flops_per_row

    def _primer_shapes(self) -> dict:
        """``{key name: shape}`` of the float entries the primer carries (subclasses add theirs)."""
        H, A, O = self.horizon, self.model.action_dim, self.model.obs_dim
        return {"plan_action": (H, A), "obs_loc": (H, O), "obs_scale": (H, O), "obs_epistemic": (H, O),
                "obs_aleatoric": (H, O), "obs_model_scale": (H, O), "reward_loc": (H, 1), "reward_scale": (H, 1)}

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer carrying the plan and its imagined statistics between steps.

        Append it (and an ``InitTracker``) to the env so that the warm start,
        and the gated planner's cache, survive ``step_mdp`` in collectors.
        """
        specs = {self._keys[k]: Unbounded(shape=s) for k, s in self._primer_shapes().items()}
        specs[self._keys["plan_step"]] = Unbounded(shape=(1,), dtype=torch.int64)
        return TensorDictPrimer(specs, expand_specs=True)

    # ------------------------------------------------------------- warm start
    def _shift(self, td: TensorDictBase, prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``prev [n, ..., H, A]`` shifted by the steps executed since it was planned (``plan.step + 1``).

        Returns the shifted tensor and ``valid [n, H]``: False where the shift
        ran past the stored plan's end, and on reset rows (``is_init``).
        """
        n, H = prev.shape[0], prev.shape[-2]
        step = td.get(self._keys["plan_step"], None)
        shift = torch.ones(n, 1, dtype=torch.long, device=prev.device)
        if step is not None:
            shift = step.reshape(n, 1).long().to(prev.device) + 1
        idx = torch.arange(H, device=prev.device).unsqueeze(0) + shift  # [n, H]
        valid = idx < H
        is_init = td.get(self._keys["is_init"], None)
        if is_init is not None:
            valid = valid & ~is_init.reshape(n, 1).to(prev.device)
        view = (n,) + (1,) * (prev.dim() - 3) + (H, 1)
        shifted = prev.gather(-2, idx.clamp(max=H - 1).view(view).expand_as(prev))
        return shifted, valid

    def _initial_mean(self, td: TensorDictBase, n: int) -> torch.Tensor:
        H = self.horizon
        mid = ((self.action_low + self.action_high) / 2).expand(n, H, -1)
        prev = td.get(self._keys["plan_action"], None) if self.warm_start else None
        if prev is None:
            return mid.clone()
        prev = prev.reshape(n, -1, mid.shape[-1])
        if prev.shape[1] != H:
            return mid.clone()
        shifted, valid = self._shift(td, prev.to(mid))
        return torch.where(valid.unsqueeze(-1), shifted, mid)

    def _initial_var(self, mean: torch.Tensor) -> torch.Tensor:
        """The search's first sampling variance, ``(high - low)^2 / 16`` per action dim, shaped like ``mean``."""
        return ((self.action_high - self.action_low) ** 2 / 16).expand_as(mean).clone()

    # -------------------------------------------------------------- planning
    def _search(self, td: TensorDictBase, obs: torch.Tensor, mean: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """The plan ``[n, H, A]`` from ``obs [n, O]`` and the warm-started ``mean``, and extra entries to write.

        The extra entries are ``{key name: [n, ...] tensor}``, names among
        the subclass's ``extra_keys``.
        """
        raise NotImplementedError

    def _evaluate(self, obs: torch.Tensor, samples: torch.Tensor) -> Imagination:
        """Imagined returns of ``samples [n, K, H, A]`` from ``obs [n, O]``, counted and non-finite-checked."""
        result = imagine(self.model, self.env.reward_fn, obs, samples, self.particles,
                         termination_fn=self.env.termination_fn)
        n, K_, H = samples.shape[:3]
        self._count_rows(n * K_ * self.particles * H)
        if result.num_nonfinite_particles:
            self._count_nonfinite(result)
        return result

    def _count_nonfinite(self, result) -> None:
        self.counters["nonfinite"] += result.num_nonfinite
        self.counters["nonfinite_particles"] += result.num_nonfinite_particles
        if self._warned_nonfinite:
            return
        self._warned_nonfinite = True
        by_member = result.nonfinite_by_member.tolist()
        total = result.returns.numel() * self.particles
        warnings.warn(
            f"{type(self).__name__}: {result.num_nonfinite_particles} of {total} imagined particles have a NaN "
            f"or inf return (per ensemble member: {by_member}); they are left out of their candidates' "
            f"mean return and {result.num_nonfinite} candidates without a finite particle rank last. "
            f"Counted in planner.counters['nonfinite_particles'] and ['nonfinite']; this planner "
            f"warns only once.",
            RuntimeWarning, stacklevel=3,
        )

    @torch.no_grad()
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        return self._plan(td)[0][:, 0].reshape(*td.batch_size, -1)

    def _plan(self, td: TensorDictBase) -> tuple[torch.Tensor, dict]:
        obs = td.get(self._keys["observation"])
        O = self.model.obs_dim
        if obs.shape[-1] != O or obs.shape[:-1] != td.batch_size:
            raise ValueError(
                f"{type(self).__name__} expects {self._keys['observation']!r} of shape [*batch, {O}] "
                f"with batch {tuple(td.batch_size)}, got {tuple(obs.shape)}"
            )
        n = td.numel()
        obs = obs.reshape(n, O).to(self.action_low)
        self._check_finite(obs, td.batch_size)
        return self._search(td, obs, self._initial_mean(td, n))

    def _check_finite(self, obs: torch.Tensor, batch: torch.Size) -> None:
        check_finite_observation(obs, batch, self._keys["observation"], type(self).__name__)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase, tensordict_out=None, **kwargs) -> TensorDictBase:
        start = time.perf_counter()
        plan, extra = self._plan(tensordict)
        batch = tensordict.batch_size
        n = plan.shape[0]
        self.write_imagination(tensordict, tensordict.get(self._keys["observation"]).reshape(n, -1).to(plan), plan)
        H, A = plan.shape[1:]
        tensordict.set(self._keys["plan_action"], plan.reshape(*batch, H, A))
        tensordict.set(
            self._keys["plan_step"], torch.zeros(*batch, 1, dtype=torch.long, device=plan.device)
        )
        for name, value in extra.items():
            tensordict.set(self._keys[name], value.reshape(*batch, *value.shape[1:]))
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
        self._count_rows(plan.shape[0] * self.particles * plan.shape[1])
        H = plan.shape[1]
        for name, value in (("obs_loc", im.obs_loc), ("obs_scale", im.obs_var),
                            ("obs_epistemic", im.obs_epistemic), ("obs_aleatoric", im.obs_aleatoric),
                            ("obs_model_scale", im.obs_model_var)):
            value = value[:, 0] if name == "obs_loc" else value[:, 0].sqrt()
            td.set(self._keys[name], value.reshape(*batch, H, -1))
        td.set(self._keys["reward_loc"], im.reward_loc[:, 0].reshape(*batch, H, 1))
        td.set(self._keys["reward_scale"], im.reward_var[:, 0].sqrt().reshape(*batch, H, 1))
