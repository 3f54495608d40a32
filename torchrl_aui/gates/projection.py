"""Shared machinery of the gates that re-project the plan from the real state (FUT, BICHO)."""
from __future__ import annotations

import numbers

import torch

from ..planners.imagine import Imagination, check_particles, imagine
from .base import ReplanGate, check_nonnegative, gather_steps

__all__ = ["ProjectionGate", "gaussian_kl", "REDUCTIONS", "ALIGNMENTS"]

REDUCTIONS = ("sum", "mean", "max")
ALIGNMENTS = ("time", "plan_start")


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


class ProjectionGate(ReplanGate):
    """Base of FUT and BICHO: re-project the rest of the plan and compare with the plan.

    At candidate index ``i`` the remaining actions ``plan.action[i:]`` are
    rolled out from the state actually reached with ``particles`` TS-inf
    particles through the planner's ensemble (one fused
    :func:`~torchrl_aui.planners.imagine` call for all rows). Step ``j`` of
    this projection, ``p'_j``, is the distribution after action ``i + j``.
    Over the next ``L = min(lookahead, H - i)`` steps it is compared with the
    plan's distribution ``p*`` by ``KL(p'_j || p*_j)`` of diagonal Gaussians,
    summed over dims, and reduced over the ``L`` steps.

    * ``align="time"`` (default): ``p*_j`` is plan step ``i + j``, the same
      future instant (the paper's Alg. 5, and the text of Alg. 6).
    * ``align="plan_start"``: ``p*_j`` is plan step ``j``, the start of the
      plan, literally as Alg. 6 writes ``p*_{r(t+1:L)}``; it asks whether the
      future still looks like the plan looked when it was made (an
      equilibrium test).
    * ``reduce="sum"`` (default) is the KL of the joint over the window with
      independent steps; ``"mean"`` divides by ``L`` so that ``beta`` does
      not depend on how much of the window is left near the end of the plan;
      ``"max"`` takes the worst step.

    Both variances get ``var_floor`` added before the KL, so a deterministic
    model (zero std) gives a finite, very large divergence instead of a
    division by zero. Rows are processed together: the window is padded to
    the longest ``L`` in the batch and padded steps are masked out. The plan
    is trusted iff the score is ``< beta`` (a diverged, non-finite projection
    scores ``inf``).

    Subclasses implement :meth:`distributions`.

    Args:
        beta: the KL threshold, ``>= 0``.
        lookahead: ``LA >= 1``, the steps compared.
        planner: the :class:`~torchrl_aui.planners.CEMPlanner` whose ensemble,
            reward and termination functions are used; bound automatically by
            :class:`~torchrl_aui.gated.GatedPlanner` when omitted. The gate
            references it, it does not own it.
        particles: re-projection particles (default: the planner's).
        reduce: ``"sum"``, ``"mean"`` or ``"max"`` over steps.
        align: ``"time"`` or ``"plan_start"``.
        var_floor: added to both variances.
    """

    threshold_name = "beta"
    strict = True
    needs_planner = True

    def __init__(self, beta: float, lookahead: int, *, planner=None, particles: int | None = None,
                 reduce: str = "sum", align: str = "time", var_floor: float = 1e-6):
        super().__init__()
        name = type(self).__name__
        self.beta = check_nonnegative("beta", beta, name)
        if isinstance(lookahead, bool) or not isinstance(lookahead, numbers.Integral) or lookahead < 1:
            raise ValueError(f"{name}: lookahead must be an integer >= 1, got {lookahead!r}")
        if reduce not in REDUCTIONS:
            raise ValueError(f"{name}: reduce must be one of {REDUCTIONS}, got {reduce!r}")
        if align not in ALIGNMENTS:
            raise ValueError(f"{name}: align must be one of {ALIGNMENTS}, got {align!r}")
        if particles is not None and (isinstance(particles, bool) or int(particles) != particles or particles < 1):
            raise ValueError(f"{name}: particles must be None or an integer >= 1, got {particles!r}")
        if not var_floor > 0:
            raise ValueError(f"{name}: var_floor must be > 0, got {var_floor}")
        self.lookahead = int(lookahead)
        self.reduce = reduce
        self.align = align
        self.var_floor = float(var_floor)
        self._particles = None if particles is None else int(particles)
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

    def project(self, obs: torch.Tensor, actions: torch.Tensor) -> Imagination:
        """Rolls ``actions [N, L, A]`` out from ``obs [N, O]``; per-step stats ``[N, 1, L, .]``."""
        planner = self._require_planner()
        model = planner.model
        P = self.particles
        im = imagine(model, planner.env.reward_fn, obs.to(model.device), actions.unsqueeze(1), P,
                     termination_fn=planner.env.termination_fn, stats=True)
        self.counters["model_rows"] += actions.shape[0] * P * actions.shape[1]
        return im

    # --------------------------------------------------------------- gating
    def distributions(self, td, im: Imagination, ref: torch.Tensor):
        """Re-projected and planned Gaussians over the window.

        Args:
            td: the ``[N]`` rows being evaluated.
            im: the projection, per-step stats ``[N, 1, L, .]``.
            ref: ``[N, L]`` plan indices to compare step ``j`` with.

        Returns:
            ``(p_loc, p_var, q_loc, q_scale)``, each ``[N, L, D]``.
        """
        raise NotImplementedError

    def step_kl(self, p_loc, p_var, q_loc, q_scale) -> torch.Tensor:
        """``KL(p' || p*)`` per window step ``[N, L]``: summed over dims, both variances floored."""
        q_var = q_scale.to(p_var).square() + self.var_floor
        return gaussian_kl(p_loc, p_var + self.var_floor, q_loc.to(p_loc), q_var).sum(-1)

    def trust(self, td, step):
        obs = td.get(self.keys["observation"])
        plan = td.get(self.keys["plan_action"])
        H = plan.shape[1]
        length = (H - step).clamp(max=self.lookahead)
        L = int(length.max())
        j = torch.arange(L, device=step.device)
        valid = j < length.unsqueeze(-1)
        future = (step.unsqueeze(-1) + j).clamp(max=H - 1)
        im = self.project(obs, gather_steps(plan, future))
        ref = future if self.align == "time" else j.expand_as(future)
        kl = self.step_kl(*self.distributions(td, im, ref))
        kl = kl.masked_fill(~torch.isfinite(kl), float("inf")).masked_fill(~valid, 0.0)
        if self.reduce == "sum":
            score = kl.sum(-1)
        elif self.reduce == "mean":
            score = kl.sum(-1) / length.to(kl)
        else:
            score = kl.amax(-1)
        return score < self.beta, score

    def extra_repr(self) -> str:
        return (f"beta={self.beta}, lookahead={self.lookahead}, reduce={self.reduce!r}, "
                f"align={self.align!r}, particles={self._particles}")
