"""Fused TS-infinity rollout of action sequences through a probabilistic ensemble.

This is the planner's hot loop and the gates' re-projection: one tensor loop
over the horizon, no tensordicts and no environment calls inside it.

Particle ``p`` of every candidate is propagated by member ``p % E`` for the
whole trajectory (TS-infinity). States are kept as ``[E, rows, O]`` so that
each step is one stacked forward over all members. Only the dynamics are
stepped one at a time: the whole trajectory is kept, and rewards and
terminations are evaluated once over all steps after the loop.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..models.ensemble import ProbabilisticEnsemble

__all__ = ["Imagination", "imagine", "check_particles"]

# Below this many candidates the shared first step saves little, and BLAS may
# take a different kernel for so few rows (last-bit differences).
_SHARED_START_MIN_ROWS = 64


@dataclass
class Imagination:
    """Result of :func:`imagine` for ``N`` start states and ``K`` candidates.

    ``returns`` is ``[N, K]``: the mean over a candidate's particles of their
    summed reward. A particle whose summed reward is NaN or inf (a NaN or inf
    model output or reward anywhere along its trajectory) is left out of that
    mean and of every statistic below; a candidate none of whose particles is
    finite gets ``-inf``. ``num_nonfinite`` counts those candidates,
    ``num_nonfinite_particles`` the particles left out, and
    ``nonfinite_by_member`` ``[E]`` the latter per ensemble member (particle
    ``p`` belongs to member ``p % E``).

    The per-step statistics, present when ``stats=True``, are
    ``[N, K, H, O]`` (observation) and ``[N, K, H]`` (reward):
    ``obs_loc``/``obs_var`` are the moments of the particle mixture, split
    into ``obs_epistemic`` (variance of the per-member means) and
    ``obs_aleatoric`` (the rest, i.e. the average within-member variance).
    ``obs_model_var`` is the ensemble's own predicted variance of that step,
    averaged over members and particles: unlike the mixture variance it does
    not include the spread of the particles, so it does not accumulate along
    the horizon. With particles left out, members weigh by their finite
    particles; a candidate without any has NaN statistics.
    """

    returns: torch.Tensor
    num_nonfinite: int
    num_nonfinite_particles: int = 0
    nonfinite_by_member: torch.Tensor | None = None
    obs_loc: torch.Tensor | None = None
    obs_var: torch.Tensor | None = None
    obs_epistemic: torch.Tensor | None = None
    obs_aleatoric: torch.Tensor | None = None
    obs_model_var: torch.Tensor | None = None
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
    noise_groups: int = 1,
) -> Imagination:
    """Propagates ``particles`` TS-inf particles per candidate action sequence.

    The first step, where a candidate's particles share their state and
    action, is predicted once per candidate (when there are many candidates)
    and then sampled per particle; the result equals predicting every
    particle up to BLAS rounding. Memory grows as ``H * N * K * particles *
    (O + A)``.

    Args:
        model: the ensemble (``E`` members).
        reward_fn: ``r(obs, action, next_obs)``, batched over any leading
            dims; it is called once with ``[H, E, rows, .]`` tensors.
        obs: start states ``[N, O]``.
        actions: candidate sequences ``[N, K, H, A]``.
        particles: particles per candidate, a multiple of ``E``.
        termination_fn: optional boolean ``done(obs, action, next_obs)``,
            batched and called like ``reward_fn``; rewards after a particle's
            first termination are not counted.
        stats: also return per-step state and reward distributions.
        noise_groups: the ``N`` start states form this many equal, consecutive
            groups whose particles draw the same noise (common random
            numbers): the difference between two groups' rollouts of the same
            actions is then due to their start states, not to sampling.
    """
    E = model.ensemble_size
    m = check_particles(particles, E)
    N, K, H, A = actions.shape
    if noise_groups < 1 or N % noise_groups:
        raise ValueError(f"noise_groups ({noise_groups}) must divide the number of start states ({N})")
    states, act, locs, vars_ = _rollout(model, obs, actions, m, noise_groups, stats)
    r = reward_fn(states[:-1], act, states[1:]).reshape(H, E, N * K * m)
    if termination_fn is not None:
        done = termination_fn(states[:-1], act, states[1:]).reshape(H, E, N * K * m)
        alive = torch.ones_like(done)
        alive[1:] = ~done[:-1].to(torch.uint8).cummax(0).values.bool()
        r = torch.where(alive, r, 0.0)  # what a particle imagines after it ended, NaN included, does not count
    out, keep = _returns(r.sum(0).view(E, N, K, m))
    if stats:
        _add_distributions(out, locs.view(E, H, N, K, m, -1), vars_.view(E, H, N, K, m, -1),
                           r.transpose(0, 1).contiguous().view(E, H, N, K, m), keep)
    return out


def _rollout(model: ProbabilisticEnsemble, obs: torch.Tensor, actions: torch.Tensor, m: int, noise_groups: int,
             stats: bool):
    """The TS-inf particle states ``[H + 1, E, rows, O]``, the actions ``[H, E, rows, A]`` and, with
    ``stats``, the predicted means and variances ``[E, H, rows, O]`` (else ``None``)."""
    E = model.ensemble_size
    N, K, H, A = actions.shape
    O = obs.shape[-1]
    rows = N * K * m
    # states[t, e, (n, k, j)] is particle j * E + e of candidate k of start n at step t
    states = obs.new_empty(H + 1, E, rows, O)
    states[0].view(E, N, K, m, O).copy_(obs.view(1, N, 1, 1, O).expand(E, N, K, m, O))
    act = actions.permute(2, 0, 1, 3).reshape(H, 1, N, K, 1, A)
    act = act.expand(H, E, N, K, m, A).reshape(H, E, rows, A)
    locs = vars_ = None
    if stats:
        locs = obs.new_empty(E, H, rows, O)
        vars_ = obs.new_empty(E, H, rows, O)
    for t in range(H):
        nxt = states[t + 1]
        if noise_groups > 1:
            shared = nxt.view(E, noise_groups, rows // noise_groups, O)
            shared[:, 1:].copy_(shared[:, :1].normal_().expand_as(shared[:, 1:]))
        else:
            nxt.normal_()
        if t == 0 and m > 1 and N * K >= _SHARED_START_MIN_ROWS:
            # all particles of a candidate start from the same state: predict once per candidate
            a0 = actions[:, :, 0].reshape(1, N * K, A).expand(E, N * K, A)
            loc, var = model.predict(states[0].view(E, N * K, m, O)[:, :, 0], a0)
            loc, var = loc.unsqueeze(2), var.unsqueeze(2)
            nxt = nxt.view(E, N * K, m, O)
        else:
            loc, var = model.predict(states[t], act[t])
        nxt.mul_(var.sqrt()).add_(loc)
        if stats:
            locs[:, t].view_as(nxt).copy_(loc)
            vars_[:, t].view_as(nxt).copy_(var)
    return states, act, locs, vars_


def _returns(total: torch.Tensor) -> tuple[Imagination, torch.Tensor | None]:
    """Candidate returns from the particle returns ``total [E, N, K, m]``, leaving out non-finite particles.

    Returns the :class:`Imagination` and the mask of finite particles (``None`` when all are).
    """
    E = total.shape[0]
    finite = torch.isfinite(total)
    num_bad_particles = finite.numel() - int(finite.sum())
    if not num_bad_particles:
        return Imagination(returns=total.mean(dim=(0, 3)), num_nonfinite=0,
                           nonfinite_by_member=torch.zeros(E, dtype=torch.long, device=total.device)), None
    count = finite.sum(dim=(0, 3))
    returns = total.masked_fill(~finite, 0.0).sum(dim=(0, 3)) / count
    empty = count == 0
    out = Imagination(returns=returns.masked_fill(empty, float("-inf")), num_nonfinite=int(empty.sum()),
                      num_nonfinite_particles=num_bad_particles, nonfinite_by_member=(~finite).sum(dim=(1, 2, 3)))
    return out, finite


def _add_distributions(out: Imagination, loc: torch.Tensor, var: torch.Tensor, rew: torch.Tensor,
                       keep: torch.Tensor | None) -> None:
    """Sets the per-step state and reward distributions of ``out`` from ``loc``/``var`` ``[E, H, N, K, m, O]``
    and ``rew`` ``[E, H, N, K, m]``, over the particles in ``keep`` (all when ``None``)."""
    if keep is None:
        mix_loc = loc.mean(dim=(0, 4))
        model_var = var.mean(dim=(0, 4))
        total_var = model_var + loc.var(dim=(0, 4), unbiased=False)
        member_loc = loc.mean(dim=4)  # [E, H, N, K, O]
        epistemic = member_loc.var(dim=0, unbiased=False)
        reward_loc = rew.mean(dim=(0, 4))
        reward_var = rew.var(dim=(0, 4), unbiased=False)
    else:
        mix_loc, model_var, total_var, epistemic, reward_loc, reward_var = _finite_moments(loc, var, rew, keep)
    aleatoric = (total_var - epistemic).clamp_min(0.0)

    def nk_first(x):  # [H, N, K, ...] -> [N, K, H, ...]
        return x.movedim(0, 2)

    out.obs_loc = nk_first(mix_loc)
    out.obs_var = nk_first(total_var)
    out.obs_epistemic = nk_first(epistemic)
    out.obs_aleatoric = nk_first(aleatoric)
    out.obs_model_var = nk_first(model_var)
    out.reward_loc = nk_first(reward_loc)
    out.reward_var = nk_first(reward_var)


def _finite_moments(loc, var, rew, keep):
    """The statistics of :func:`imagine` over the particles in ``keep`` only.

    ``loc``/``var`` are ``[E, H, N, K, m, O]``, ``rew`` ``[E, H, N, K, m]``,
    ``keep`` ``[E, N, K, m]``. Members weigh by their kept particles, so the
    law of total variance still splits ``total_var`` into the epistemic part
    and the rest.
    """
    E, N, K, m = keep.shape
    k6 = keep.view(E, 1, N, K, m, 1)
    k5 = keep.view(E, 1, N, K, m)
    count = keep.sum(dim=(0, 3)).view(1, N, K, 1).to(loc.dtype)  # broadcasts over [H, N, K, O]

    def mean(x, k, n):  # masked mean over members and particles
        return torch.where(k, x, 0.0).sum(dim=(0, 4)) / n

    mix_loc = mean(loc, k6, count)
    model_var = mean(var, k6, count)
    total_var = model_var + mean((loc - mix_loc.unsqueeze(0).unsqueeze(4)).square(), k6, count)
    per_member = keep.sum(dim=3).view(E, 1, N, K, 1).to(loc.dtype)
    member_loc = torch.where(k6, loc, 0.0).sum(dim=4) / per_member.clamp_min(1.0)  # [E, H, N, K, O]
    spread = (member_loc - mix_loc.unsqueeze(0)).square() * per_member
    epistemic = spread.sum(dim=0) / count
    rcount = count.squeeze(-1)
    reward_loc = mean(rew, k5, rcount)
    reward_var = mean((rew - reward_loc.unsqueeze(0).unsqueeze(4)).square(), k5, rcount)
    return mix_loc, model_var, total_var, epistemic, reward_loc, reward_var
