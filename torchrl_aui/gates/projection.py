"""Shared machinery of the gates that re-project the plan from the real state (FUT, BICHO, ReturnGap).

The paper's Alg. 5 and 6 leave several things open (which steps are compared,
over which window, how the steps are combined, which variance the plan's
distribution has, which way the KL goes, how a zero variance is handled).
Each reading is a named option here, so that it can be chosen and measured;
``docs/gates.md`` lists them with what the paper writes and what was measured.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch

from ..planners.imagine import Imagination, check_particles, imagine
from .gate import ReplanGate, check_nonnegative, check_optional_count, gather_steps

__all__ = ["ProjectionGate", "KLProjectionGate", "Window", "gaussian_kl", "REDUCTIONS", "ALIGNMENTS", "WINDOWS",
           "DIRECTIONS", "FLOORS"]

REDUCTIONS = ("sum", "mean", "max")
ALIGNMENTS = ("time", "plan_start")
WINDOWS = ("remaining", "shrinking")
DIRECTIONS = ("forward", "reverse")
FLOORS = ("absolute", "relative")


def gaussian_kl(p_loc: torch.Tensor, p_var: torch.Tensor, q_loc: torch.Tensor,
                q_var: torch.Tensor) -> torch.Tensor:
    """Elementwise ``KL(N(p_loc, p_var) || N(q_loc, q_var))`` of univariate Gaussians.

    Summing over the last dim gives the KL of diagonal multivariate Gaussians.

    Examples:
        >>> import torch
        >>> gaussian_kl(torch.tensor(1.0), torch.tensor(1.0), torch.tensor(0.0), torch.tensor(1.0))
        tensor(0.5000)
    """
    return 0.5 * (torch.log(q_var / p_var) + (p_var + (p_loc - q_loc).square()) / q_var - 1.0)


def _choice(owner: str, name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{owner}: {name} must be one of {allowed}, got {value!r}")
    return value


@dataclass
class Window:
    """What a projection gate compares, for ``N`` rows and a window padded to ``L`` steps.

    Attributes:
        step: ``[N]`` candidate indices (actions executed so far).
        actions: ``[N, L, A]`` the plan's remaining actions that were re-projected.
        ref: ``[N, L]`` plan indices that projection step ``j`` is compared with.
        valid: ``[N, L]`` bool, the step is inside the row's window.
    """

    step: torch.Tensor
    actions: torch.Tensor
    ref: torch.Tensor
    valid: torch.Tensor


class ProjectionGate(ReplanGate):
    """Base of the gates that re-project the rest of the plan from the state actually reached.

    At candidate index ``i`` (actions executed so far) the remaining actions
    ``plan.action[i:]`` are rolled out from the real state with ``particles``
    TS-inf particles through the planner's ensemble, one fused
    :func:`~torchrl_aui.planners.imagine` call for all rows. Step ``j`` of the
    projection, ``p'_j``, is the distribution after action ``i + j``. A
    subclass scores each step of the window against the plan
    (:meth:`step_scores`); the scores are reduced over the window and the plan
    is trusted iff the result is ``< beta`` (a non-finite step scores ``inf``).

    Options (each one a reading of the paper's Alg. 5/6):

    * ``window``: how many steps are compared.
      ``"remaining"``: ``L = min(lookahead, H - i)``, at most ``lookahead``
      steps of what is left of the plan.
      ``"shrinking"``: the paper's ``L = min(H, LA - i')`` with its plan age
      ``i' = i - 1`` (0 at the first check after a replan), so the window
      shrinks as the plan ages; it never drops below one step.
    * ``align``: what projection step ``j`` is compared with.
      ``"time"``: plan step ``i + j``, the same future instant.
      ``"plan_start"``: plan step ``j``, literally Alg. 6's ``p*_{r(t+1:L)}``:
      does the future still look like it looked when the plan was made (an
      equilibrium test).
    * ``reduce``: ``"sum"`` over the window (the KL of the joint with
      independent steps), ``"mean"`` (the sum over ``L``, so ``beta`` does
      not depend on the window's length) or ``"max"`` (the worst step).

    Rows are processed together: the window is padded to the longest ``L``
    in the batch and padded steps are masked out.

    Args:
        beta: the threshold, ``>= 0``.
        lookahead: ``LA >= 1``.
        planner: the :class:`~torchrl_aui.planners.CEMPlanner` whose ensemble,
            reward and termination functions are used; bound automatically by
            :class:`~torchrl_aui.gated.GatedPlanner` when omitted. The gate
            references it, it does not own it.
        particles: re-projection particles (default: the planner's).
        reduce: ``"sum"``, ``"mean"`` or ``"max"``.
        align: ``"time"`` or ``"plan_start"``.
        window: ``"remaining"`` or ``"shrinking"``.
    """

    threshold_name = "beta"
    strict = True
    needs_planner = True

    @classmethod
    def label(cls, name, params):
        """``NAME``, the look-ahead in two digits, ``β`` and its value, then any other parameter: ``FUT01β4``."""
        extra = "".join(f",{k}={v}" for k, v in params.items() if k not in ("beta", "lookahead"))
        beta = f"β{params['beta']:g}" if "beta" in params else ""
        return f"{name.upper()}{int(params.get('lookahead', 1)):02d}{beta}{extra}"

    def __init__(self, beta: float, lookahead: int, *, planner=None, particles: int | None = None,
                 reduce: str = "sum", align: str = "time", window: str = "remaining"):
        super().__init__()
        name = type(self).__name__
        self.beta = check_nonnegative("beta", beta, name)
        if isinstance(lookahead, bool) or not isinstance(lookahead, numbers.Integral) or lookahead < 1:
            raise ValueError(f"{name}: lookahead must be an integer >= 1, got {lookahead!r}")
        self.lookahead = int(lookahead)
        self.reduce = _choice(name, "reduce", reduce, REDUCTIONS)
        self.align = _choice(name, "align", align, ALIGNMENTS)
        self.window = _choice(name, "window", window, WINDOWS)
        self._particles = check_optional_count("particles", particles, name)
        object.__setattr__(self, "_planner", None)
        if planner is not None:
            self.bind(planner)

    # -------------------------------------------------------------- planner
    @property
    def planner(self):
        """The planner whose components the projection uses (None until bound)."""
        return self.__dict__["_planner"]

    def bind(self, planner) -> "ProjectionGate":
        """Uses ``planner``'s ensemble, reward/termination functions and particle count."""
        name = type(self).__name__
        env = getattr(planner, "env", None)
        model = getattr(planner, "model", None)
        if model is None or not hasattr(model, "predict") or getattr(env, "reward_fn", None) is None:
            raise TypeError(
                f"{name} re-projects through the planner's ensemble and reward function: "
                f"expected a CEMPlanner-like object with .model and .env.reward_fn, got "
                f"{type(planner).__name__}"
            )
        check_particles(self._particles or planner.particles, model.ensemble_size)
        object.__setattr__(self, "_planner", planner)
        return self

    @property
    def particles(self) -> int:
        """Particles per re-projection."""
        return self._particles or self._require_planner().particles

    def _require_planner(self):
        planner = self.planner
        if planner is None:
            name = type(self).__name__
            raise RuntimeError(
                f"{name} is not bound to a planner: pass planner= ({name}(beta, lookahead, "
                f"planner=planner)) or wrap it in a GatedPlanner"
            )
        return planner

    def project(self, obs: torch.Tensor, actions: torch.Tensor, *, noise_groups: int = 1) -> Imagination:
        """Rolls ``actions [N, L, A]`` out from ``obs [N, O]``; per-step stats ``[N, 1, L, .]``.

        ``noise_groups`` is passed to :func:`~torchrl_aui.planners.imagine`.
        """
        planner = self._require_planner()
        model = planner.model
        P = self.particles
        im = imagine(model, planner.env.reward_fn, obs.to(model.device), actions.unsqueeze(1), P,
                     termination_fn=planner.env.termination_fn, stats=True, noise_groups=noise_groups)
        rows = actions.shape[0] * P * actions.shape[1]
        self.counters["model_rows"] += rows
        self.counters["flops"] += rows * model.flops_per_row
        return im

    # --------------------------------------------------------------- gating
    def window_length(self, step: torch.Tensor, horizon: int) -> torch.Tensor:
        """Steps compared at candidate indices ``step [N]`` (``1 <= step < H``): ``[N]``, at least 1."""
        left = horizon - step
        if self.window == "remaining":
            return left.clamp(max=self.lookahead)
        return torch.minimum(left, self.lookahead - step + 1).clamp(min=1)

    def step_scores(self, td, obs: torch.Tensor, window: Window) -> torch.Tensor:
        """The score of every window step ``[N, L]``; re-projects ``window.actions`` with :meth:`project`.

        Args:
            td: the ``[N]`` rows being evaluated.
            obs: ``[N, O]`` the states actually reached.
            window: the steps compared (:class:`Window`).
        """
        raise NotImplementedError(f"{type(self).__name__} must implement step_scores(td, im, ref)")

    def trust(self, td, step):
        obs = td.get(self.keys["observation"])
        plan = td.get(self.keys["plan_action"])
        H = plan.shape[1]
        length = self.window_length(step, H)
        L = int(length.max())
        j = torch.arange(L, device=step.device)
        valid = j < length.unsqueeze(-1)
        future = (step.unsqueeze(-1) + j).clamp(max=H - 1)
        actions = gather_steps(plan, future)
        ref = future if self.align == "time" else j.expand_as(future)
        scores = self.step_scores(td, obs, Window(step, actions, ref, valid))
        scores = scores.masked_fill(~torch.isfinite(scores), float("inf"))
        if self.reduce == "max":
            score = scores.masked_fill(~valid, float("-inf")).amax(-1)
        else:
            score = scores.masked_fill(~valid, 0.0).sum(-1)
            if self.reduce == "mean":
                score = score / length.to(score)
        return score < self.beta, score

    def extra_repr(self) -> str:
        return (f"beta={self.beta}, lookahead={self.lookahead}, reduce={self.reduce!r}, "
                f"align={self.align!r}, window={self.window!r}, particles={self._particles}")


class KLProjectionGate(ProjectionGate):
    """A projection gate whose step score is ``KL(p'_j || p*_j)`` of diagonal Gaussians (FUT, BICHO).

    A subclass names the plan's entries it compares with in :attr:`plan_keys`
    (key names of the mean and the std, ``[*B, H, D]``) and returns the
    projection's matching moments from :meth:`projected`. The KL is summed
    over the ``D`` dims.

    Further options:

    * ``direction``: ``"forward"`` is ``KL(p' || p*)`` as the paper writes
      it; ``"reverse"`` is ``KL(p* || p')``.
    * ``floor``: what is added to both variances before the KL, so that a
      zero std gives a large finite divergence instead of a division by zero.
      ``"absolute"``: ``var_floor``. ``"relative"``: ``var_floor`` times the
      plan's mean variance over its ``H`` steps (per row and dim, never below
      ``1e-30``), which makes the score independent of the units.

    Args:
        beta, lookahead, planner, particles, reduce, align, window: see
            :class:`ProjectionGate`.
        direction: ``"forward"`` or ``"reverse"``.
        floor: ``"absolute"`` or ``"relative"``.
        var_floor: ``> 0``, the floor (absolute) or its ratio (relative).
    """

    plan_keys: tuple[str, str] = ()

    def __init__(self, beta: float, lookahead: int, *, direction: str = "forward", floor: str = "absolute",
                 var_floor: float = 1e-6, **options):
        super().__init__(beta, lookahead, **options)
        name = type(self).__name__
        self.direction = _choice(name, "direction", direction, DIRECTIONS)
        self.floor = _choice(name, "floor", floor, FLOORS)
        if not var_floor > 0:
            raise ValueError(f"{name}: var_floor must be > 0, got {var_floor}")
        self.var_floor = float(var_floor)

    def projected(self, im: Imagination) -> tuple[torch.Tensor, torch.Tensor]:
        """The projection's mean and variance over the window, each ``[N, L, D]``."""
        raise NotImplementedError(f"{type(self).__name__} must implement projected(im)")

    def compare(self, td, im: Imagination, ref: torch.Tensor):
        """``(p_loc, p_var, q_loc, q_var, floor)``: projection and plan over the window, ``[N, L, D]``.

        ``floor`` broadcasts against them (a float or ``[N, 1, D]``).
        """
        loc_name, scale_name = self.plan_keys
        scale = td.get(self.keys[scale_name])
        q_loc = gather_steps(td.get(self.keys[loc_name]), ref)
        q_var = gather_steps(scale, ref).square()
        p_loc, p_var = self.projected(im)
        if self.floor == "absolute":
            floor = self.var_floor
        else:
            floor = (self.var_floor * scale.square().mean(1, keepdim=True)).clamp_min(1e-30)
        return p_loc, p_var, q_loc.to(p_loc), q_var.to(p_var), floor

    def step_kl(self, p_loc, p_var, q_loc, q_var, floor) -> torch.Tensor:
        """The floored per-step KL in the gate's direction, summed over dims: ``[N, L]``."""
        p_var, q_var = p_var + floor, q_var + floor
        if self.direction == "forward":
            return gaussian_kl(p_loc, p_var, q_loc, q_var).sum(-1)
        return gaussian_kl(q_loc, q_var, p_loc, p_var).sum(-1)

    def step_scores(self, td, obs, window):
        im = self.project(obs, window.actions)
        return self.step_kl(*self.compare(td, im, window.ref))

    def extra_repr(self) -> str:
        return (super().extra_repr() + f", direction={self.direction!r}, floor={self.floor!r}, "
                f"var_floor={self.var_floor}")
