"""Fused TS-infinity rollout of action sequences through a probabilistic ensemble.

This is the planner's hot loop and the gates' re-projection: one tensor loop
over the horizon, no tensordicts and no environment calls inside it.

Particle ``p`` of every candidate is propagated by member ``p % E`` for the
whole trajectory (TS-infinity). States are kept as ``[E, rows, O]`` so that
each step is one stacked forward over all members.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..models.ensemble import ProbabilisticEnsemble

__all__ = ["Imagination", "imagine", "check_particles"]


@dataclass
class Imagination:
    """Result of :func:`imagine` for ``N`` start states and ``K`` candidates.

    ``returns`` is ``[N, K]`` (mean over particles of the summed reward; NaN
    and inf become ``-inf``). The per-step statistics, present when
    ``stats=True``, are ``[N, K, H, O]`` (observation) and ``[N, K, H]``
    (reward): ``obs_loc``/``obs_var`` are the moments of the particle mixture,
    split into ``obs_epistemic`` (variance of the per-member means) and
    ``obs_aleatoric`` (the rest, i.e. the average within-member variance).
    """

    returns: torch.Tensor
    num_nonfinite: int
    obs_loc: torch.Tensor | None = None
    obs_var: torch.Tensor | None = None
    obs_epistemic: torch.Tensor | None = None
    obs_aleatoric: torch.Tensor | None = None
    reward_loc: torch.Tensor | None = None
    reward_var: torch.Tensor | None = None


def check_particles(particles: int, ensemble_size: int) -> int:
    """Particles per member; raises unless ``particles`` is a positive multiple of ``E``."""
    if particles < 1 or particles % ensemble_size:
        raise ValueError(
            f"particles ({particles}) must be a positive multiple of the ensemble size "
            f"({ensemble_size}) so that TS-inf gives every member the same number of particles"
        )
    return particles // ensemble_size


def imagine(
    model: ProbabilisticEnsemble,
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
    obs: torch.Tensor,
    actions: torch.Tensor,
    particles: int,
    *,
    termination_fn: Callable | None = None,
    stats: bool = False,
) -> Imagination:
    """Propagates ``particles`` TS-inf particles per candidate action sequence.

    Args:
        model: the ensemble (``E`` members).
        reward_fn: batched ``r(obs, action, next_obs)``.
        obs: start states ``[N, O]``.
        actions: candidate sequences ``[N, K, H, A]``.
        particles: particles per candidate, a multiple of ``E``.
        termination_fn: optional ``done(obs, action, next_obs)``; rewards after
            a particle's first termination are not counted.
        stats: also return per-step state and reward distributions.
    """
    E = model.ensemble_size
    m = check_particles(particles, E)
    N, K, H, A = actions.shape
    O = obs.shape[-1]
    rows = N * K * m
    # state[e, (n, k, j)] is particle j * E + e of candidate k of start n
    state = obs.view(1, N, 1, 1, O).expand(E, N, K, m, O).reshape(E, rows, O)
    act = actions.permute(2, 0, 1, 3).unsqueeze(0).unsqueeze(-2)  # [1, H, N, K, 1, A]
    act = act.expand(E, H, N, K, m, A).reshape(E, H, rows, A)
    total = state.new_zeros(E, rows)
    alive = None
    if stats:
        locs, vars_, rewards = [], [], []
    for t in range(H):
        a = act[:, t]
        loc, var = model.predict(state, a)
        nxt = loc + var.sqrt() * torch.randn_like(loc)
        r = reward_fn(state, a, nxt)
        if termination_fn is not None:
            alive = torch.ones_like(r, dtype=torch.bool) if alive is None else alive
            r = r * alive
            alive = alive & ~termination_fn(state, a, nxt).reshape(alive.shape)
        total = total + r
        if stats:
            locs.append(loc)
            vars_.append(var)
            rewards.append(r)
        state = nxt
    # [E, N, K, m] -> mean over members and particles
    returns = total.view(E, N, K, m).mean(dim=(0, 3))
    bad = ~torch.isfinite(returns)
    num_bad = int(bad.sum())
    if num_bad:
        returns = returns.masked_fill(bad, float("-inf"))
    out = Imagination(returns=returns, num_nonfinite=num_bad)
    if stats:
        loc = torch.stack(locs, 1).view(E, H, N, K, m, O)
        var = torch.stack(vars_, 1).view(E, H, N, K, m, O)
        rew = torch.stack(rewards, 1).view(E, H, N, K, m)
        mix_loc = loc.mean(dim=(0, 4))
        total_var = var.mean(dim=(0, 4)) + loc.var(dim=(0, 4), unbiased=False)
        member_loc = loc.mean(dim=4)  # [E, H, N, K, O]
        epistemic = member_loc.var(dim=0, unbiased=False)
        aleatoric = (total_var - epistemic).clamp_min(0.0)

        def nk_first(x):  # [H, N, K, ...] -> [N, K, H, ...]
            return x.movedim(0, 2)

        out.obs_loc = nk_first(mix_loc)
        out.obs_var = nk_first(total_var)
        out.obs_epistemic = nk_first(epistemic)
        out.obs_aleatoric = nk_first(aleatoric)
        out.reward_loc = nk_first(rew.mean(dim=(0, 4)))
        out.reward_var = nk_first(rew.var(dim=(0, 4), unbiased=False))
    return out
