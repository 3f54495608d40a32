"""Plan against reality: the picture of one episode of a gated planner, drawn from its rollout's keys.

:func:`plot_plan_against_reality` takes the tensordict that
``env.rollout(..., policy=GatedPlanner(...))`` returns (one env, batch
``[T]``) and draws, per selected state dimension and for the reward:

* the real trajectory (``"observation"`` then ``("next", "observation")``;
  the reward ``("next", "reward")``);
* at every replanning step ``t0`` (``("gate", "replan")``), the plan the agent
  then acts on, its imagined mean ± 2σ (``("plan", "obs", "loc")`` /
  ``("plan", "obs", "scale")``, ``("plan", "reward", "loc")`` /
  ``("plan", "reward", "scale")`` of row ``t0``): drawn bold from the real
  state at ``t0`` until the next replan, thin and faded beyond it, to the end
  of its horizon;
* the re-projections a projection gate (FUT, BICHO, ReturnGap) compared the
  plan with, when the rollout holds the optional ``("gate", "projection", ...)``
  keys of this module (see :data:`PROJECTION_KEYS`; the gates do not write
  them, :func:`torchrl_aui.experiments.replay.reproject` recomputes them after the
  episode);
* markers at the replanning steps: filled where the gate was consulted and
  refused the plan, hollow where the replan was forced (first step, plan used
  up), i.e. where ``("gate", "score")`` is NaN; with graded replanning
  (``("gate", "refresh")``, :class:`~torchrl_aui.gated.Refresh`), a refreshed
  step starts a new plan too and is marked with an orange diamond;
* underneath, the gate's score ``("gate", "score")`` at every step where it
  was consulted (log axis; symmetric log when a score is ``<= 0``), coloured
  by the decision it led to, with the threshold when one is given.

Time runs in env steps. Plan entry ``k`` of a plan made at ``t0`` is the state
after action ``k``, so it is drawn at ``t0 + k + 1``; its reward is that of
transition ``t0 + k``, drawn as a step over ``[t0 + k, t0 + k + 1)`` like the
real reward. A re-projection at a judged step ``t`` starts from the real
state at ``t``; its step ``j`` is drawn at ``t + j + 1`` (reward: ``t + j``).

Every plotted artist carries a ``gid`` (``"real"``, ``"plan:<t0>"``,
``"plan-tail:<t0>"``, ``"projection:<t>"``, ``"replan:gate"``,
``"replan:forced"``, ``"refresh"``, ``"score:kept"``, ``"score:replan"``, ``"threshold"``),
so a test or a user can find them in ``fig.axes[i]``.

This module uses only keys (layer 1): it imports nothing of the planner or
the gates, and draws on a :class:`matplotlib.figure.Figure` without touching
the global matplotlib backend.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch
from tensordict.utils import NestedKey

from .. import keys as K
from .style import new_figure, save_figure

__all__ = [
    "TASK_DIMS", "PROJECTION_STEP", "PROJECTION_OBS_LOC", "PROJECTION_OBS_SCALE", "PROJECTION_OBS_MODEL_SCALE",
    "PROJECTION_REWARD_LOC", "PROJECTION_REWARD_SCALE", "PROJECTION_SCORE", "PROJECTION_KEYS", "EpisodePlan",
    "default_dims", "episode_plans", "plot_plan_against_reality", "plot_plan_overview",
]

TASK_DIMS: dict[str, tuple[tuple[int, str], ...]] = {
    "pets_cartpole": ((1, "pole angle θ [rad] (0 down, π up)"), (0, "cart position x [m]")),
}
"""State dims worth plotting per task name: ``(index, name)`` pairs; other tasks get their first two dims.

PETS Cartpole observes ``[x, θ, ẋ, θ̇]`` (``torchrl_aui.tasks.cartpole``).
"""

# Optional keys holding the re-projections a projection gate compared against, one row per env step.
# They are not written by the gates; torchrl_aui.experiments.replay.reproject recomputes them after an episode.
PROJECTION_STEP: NestedKey = ("gate", "projection", "step")
"""``[T, 1]`` int64: the judged plan's candidate index ``i`` (actions of it executed so far); -1 where not judged."""
PROJECTION_OBS_LOC: NestedKey = ("gate", "projection", "obs", "loc")
"""``[T, L, O]``: mean of the state after the plan's action ``i + j``, re-projected from the real state (NaN padded)."""
PROJECTION_OBS_SCALE: NestedKey = ("gate", "projection", "obs", "scale")
"""``[T, L, O]``: its std over the re-projection's particles (the mixture's)."""
PROJECTION_OBS_MODEL_SCALE: NestedKey = ("gate", "projection", "obs", "model_scale")
"""``[T, L, O]``: the ensemble's own one-step std at that step (what FUT's default ``scale="model"`` compares)."""
PROJECTION_REWARD_LOC: NestedKey = ("gate", "projection", "reward", "loc")
"""``[T, L, 1]``: the re-projected reward mean of transition ``t + j``."""
PROJECTION_REWARD_SCALE: NestedKey = ("gate", "projection", "reward", "scale")
"""``[T, L, 1]``: its std over particles."""
PROJECTION_SCORE: NestedKey = ("gate", "projection", "score")
"""``[T, 1]``: the gate's score recomputed with that re-projection (NaN where not judged)."""
PROJECTION_KEYS = (PROJECTION_STEP, PROJECTION_OBS_LOC, PROJECTION_OBS_SCALE, PROJECTION_OBS_MODEL_SCALE,
                   PROJECTION_REWARD_LOC, PROJECTION_REWARD_SCALE, PROJECTION_SCORE)

NEXT_OBSERVATION: NestedKey = ("next", K.OBSERVATION)
NEXT_REWARD: NestedKey = ("next", "reward")

_REQUIRED = (K.OBSERVATION, NEXT_OBSERVATION, NEXT_REWARD, K.PLAN_OBS_LOC, K.PLAN_OBS_SCALE, K.PLAN_REWARD_LOC,
             K.PLAN_REWARD_SCALE, K.PLAN_STEP, K.GATE_REPLAN, K.GATE_SCORE)

_WHO = "plot_plan_against_reality"


@dataclass
class EpisodePlan:
    """One plan of an episode, as the rollout holds it at the step it was made.

    Attributes:
        start: the replanning step ``t0`` that made it.
        until: the next replanning step (or the episode's length ``T``): the
            agent acted on it for ``until - start`` steps.
        obs_loc, obs_scale: ``[H, O]`` imagined state after action ``k``.
        reward_loc, reward_scale: ``[H]`` imagined reward of transition ``k``.
        forced: the replan was forced (the gate's score is NaN at ``start``).
        refreshed: the plan is a refresh of the one before, not a replan.
    """

    start: int
    until: int
    obs_loc: torch.Tensor
    obs_scale: torch.Tensor
    reward_loc: torch.Tensor
    reward_scale: torch.Tensor
    forced: bool
    refreshed: bool = False


def default_dims(task: str | None, obs_dim: int) -> tuple[tuple[int, str], ...]:
    """The ``(index, name)`` state dims to plot for ``task`` (:data:`TASK_DIMS`), else the first two.

    Examples:
        >>> default_dims("pets_cartpole", 4)[0][0], default_dims("my_task", 3)
        (1, ((0, 'state dim 0'), (1, 'state dim 1')))
        >>> default_dims(None, 1)
        ((0, 'state dim 0'),)
    """
    if task in TASK_DIMS:
        return TASK_DIMS[task]
    return tuple((d, f"state dim {d}") for d in range(min(2, obs_dim)))


def _get(td, key: NestedKey) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{_WHO}: the rollout has no {key!r} entry; it needs {[k for k in _REQUIRED]}, the keys a "
                       f"GatedPlanner's rollout holds (docs/concepts.md, 'Keys written by the planner')")
    return value


def _check_rollout(td) -> int:
    if len(td.batch_size) != 1:
        raise ValueError(f"{_WHO} draws one episode: a rollout of batch [T], got batch {tuple(td.batch_size)}; "
                         f"pass one env's rows (e.g. td[0] of a [B, T] rollout)")
    T = td.batch_size[0]
    if T < 1:
        raise ValueError(f"{_WHO}: the rollout is empty")
    for key in _REQUIRED:
        _get(td, key)
    return T


def episode_plans(td) -> list[EpisodePlan]:
    """The plans of a rollout ``[T]``, one per replanning (or refreshed) step, in time order.

    Raises:
        KeyError: a key of the planner or the gate is missing (the message names it).
    """
    T = _check_rollout(td)
    replan = _get(td, K.GATE_REPLAN).reshape(T).bool()
    refresh = _refreshed(td, T)
    score = _get(td, K.GATE_SCORE).reshape(T)
    starts = (replan | refresh).nonzero().squeeze(-1).tolist()
    loc, scale = _get(td, K.PLAN_OBS_LOC), _get(td, K.PLAN_OBS_SCALE)
    rloc, rscale = _get(td, K.PLAN_REWARD_LOC), _get(td, K.PLAN_REWARD_SCALE)
    plans = []
    for n, t0 in enumerate(starts):
        until = starts[n + 1] if n + 1 < len(starts) else T
        plans.append(EpisodePlan(t0, until, loc[t0].float(), scale[t0].float(), rloc[t0].reshape(-1).float(),
                                 rscale[t0].reshape(-1).float(), bool(torch.isnan(score[t0]) & replan[t0]),
                                 bool(refresh[t0] & ~replan[t0])))
    return plans


def _refreshed(td, T: int) -> torch.Tensor:
    """``[T]``: the steps whose plan was refreshed (all ``False`` in a rollout without a refresh)."""
    refresh = td.get(K.GATE_REFRESH, None)
    return torch.zeros(T, dtype=torch.bool) if refresh is None else refresh.reshape(T).bool()


def _dims(td, dims, dim_names) -> list[tuple[int, str]]:
    O = _get(td, K.OBSERVATION).shape[-1]
    if dims is None:
        chosen = list(default_dims(None, O))
    else:
        if isinstance(dims, int):
            dims = [dims]
        chosen = []
        for d in dims:
            index, name = d if isinstance(d, tuple) else (d, f"state dim {d}")
            if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < O:
                raise ValueError(f"{_WHO}: dims: state dim {index!r} is out of range: {K.OBSERVATION!r} has {O} "
                                 f"dims (0 to {O - 1})")
            chosen.append((index, name))
    if dim_names is not None:
        dim_names = list(dim_names)
        if len(dim_names) != len(chosen):
            raise ValueError(f"{_WHO}: {len(dim_names)} dim_names for {len(chosen)} dims {[d for d, _ in chosen]}")
        chosen = [(d, name) for (d, _), name in zip(chosen, dim_names)]
    if not chosen:
        raise ValueError(f"{_WHO}: dims is empty")
    return chosen


def _style(n_plans: int, tail_steps: int, T: int) -> dict:
    """Alphas for the faded tails: the more tails overlap at a time step, the fainter each."""
    overlap = max(1.0, tail_steps / max(T, 1))
    return {"tail_line": min(0.5, 4.0 / overlap), "tail_band": min(0.08, 0.6 / overlap),
            "colors": [f"C{i % 10}" for i in range(n_plans)], "marker": 5.0 if n_plans <= 60 else 3.0}


def _limits(ax, points: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """Y limits around the real trajectory and the acted-on plans in the shown time range (tails that fly off are cut).

    They follow the x range: a zoom (``set_xlim``, also on a shared axis) sets them again.
    """
    xs = torch.cat([x.reshape(-1).float() for x, _ in points])
    ys = torch.cat([y.reshape(-1).float() for _, y in points])

    def fit(ax) -> None:
        lo, hi = ax.get_xlim()
        v = ys[(xs >= min(lo, hi)) & (xs <= max(lo, hi)) & torch.isfinite(ys)]
        if v.numel():
            low, high = float(v.min()), float(v.max())
            pad = 0.3 * (high - low) or 0.5 * max(abs(high), 1e-3)
            ax.set_ylim(low - pad, high + pad)

    fit(ax)
    ax.callbacks.connect("xlim_changed", fit)


class _Episode:
    """What the panels draw, read once from the rollout."""

    def __init__(self, td):
        self.T = T = _check_rollout(td)
        obs = _get(td, K.OBSERVATION).reshape(T, -1).float()
        last = _get(td, NEXT_OBSERVATION).reshape(T, -1)[-1:].float()
        self.states = torch.cat([obs, last])  # [T + 1, O]: s_0 .. s_T
        self.rewards = _get(td, NEXT_REWARD).reshape(T).float()
        self.replan = _get(td, K.GATE_REPLAN).reshape(T).bool()
        self.refresh = _refreshed(td, T) & ~self.replan
        self.score = _get(td, K.GATE_SCORE).reshape(T).float()
        self.plans = episode_plans(td)
        H = self.plans[0].obs_loc.shape[0] if self.plans else 0
        tail = sum(max(0, p.start + H - p.until) for p in self.plans)
        self.style = _style(len(self.plans), tail, T)
        self.projection = None
        if td.get(PROJECTION_STEP, None) is not None:
            missing = [k for k in PROJECTION_KEYS if td.get(k, None) is None]
            if missing:
                raise KeyError(f"{_WHO}: the rollout has {PROJECTION_STEP!r} but not {missing}")
            self.projection = {k: td.get(k) for k in PROJECTION_KEYS}

    # ----------------------------------------------------------------- states
    def state_panel(self, ax, d: int, name: str, projections: bool) -> None:
        x_real = torch.arange(self.T + 1)
        heads = [(x_real, self.states[:, d])]
        for n, p in enumerate(self.plans):
            color = self.style["colors"][n]
            H = p.obs_loc.shape[0]
            head = min(p.until - p.start, H)
            x = torch.arange(p.start, p.start + H + 1)
            y = torch.cat([self.states[p.start, d:d + 1], p.obs_loc[:, d]])
            s = torch.cat([torch.zeros(1), p.obs_scale[:, d]])
            ax.fill_between(x[:head + 1], (y - 2 * s)[:head + 1], (y + 2 * s)[:head + 1], color=color, alpha=0.22,
                            lw=0, gid=f"plan-band:{p.start}")
            ax.plot(x[:head + 1], y[:head + 1], color=color, lw=2.2, gid=f"plan:{p.start}", zorder=3)
            heads.append((x[:head + 1], y[:head + 1]))
            if head < H:
                ax.fill_between(x[head:], (y - 2 * s)[head:], (y + 2 * s)[head:], color=color,
                                alpha=self.style["tail_band"], lw=0, gid=f"plan-tail-band:{p.start}")
                ax.plot(x[head:], y[head:], color=color, lw=0.7, ls="--", alpha=self.style["tail_line"],
                        gid=f"plan-tail:{p.start}")
        if projections and self.projection is not None:
            self._projections(ax, lambda loc, scale, t: (self.states[t, d], loc[..., d], scale[..., d]),
                              PROJECTION_OBS_LOC, PROJECTION_OBS_SCALE, offset=1)
        ax.plot(x_real, self.states[:, d], color="k", lw=1.1, gid="real", zorder=5)
        self._markers(ax, self.states[:-1, d])
        _limits(ax, heads)
        ax.set_ylabel(name)

    # ----------------------------------------------------------------- reward
    def reward_panel(self, ax, projections: bool) -> None:
        heads = [(torch.arange(self.T), self.rewards)]
        for n, p in enumerate(self.plans):
            color = self.style["colors"][n]
            H = p.reward_loc.shape[0]
            head = min(p.until - p.start, H)
            x = torch.arange(p.start, p.start + H + 1)
            y = torch.cat([p.reward_loc, p.reward_loc[-1:]])
            s = torch.cat([p.reward_scale, p.reward_scale[-1:]])
            ax.fill_between(x[:head + 1], (y - 2 * s)[:head + 1], (y + 2 * s)[:head + 1], step="post", color=color,
                            alpha=0.22, lw=0, gid=f"plan-band:{p.start}")
            ax.plot(x[:head + 1], torch.cat([y[:head], y[head - 1:head]]), color=color, lw=2.2,
                    drawstyle="steps-post", gid=f"plan:{p.start}", zorder=3)
            heads.append((x[:head], y[:head]))
            if head < H:
                ax.fill_between(x[head:], (y - 2 * s)[head:], (y + 2 * s)[head:], step="post", color=color,
                                alpha=self.style["tail_band"], lw=0, gid=f"plan-tail-band:{p.start}")
                ax.plot(x[head:], y[head:], color=color, lw=0.7, ls="--", alpha=self.style["tail_line"],
                        drawstyle="steps-post", gid=f"plan-tail:{p.start}")
        if projections and self.projection is not None:
            self._projections(ax, lambda loc, scale, t: (None, loc[..., 0], scale[..., 0]),
                              PROJECTION_REWARD_LOC, PROJECTION_REWARD_SCALE, offset=0)
        x = torch.arange(self.T + 1)
        ax.plot(x, torch.cat([self.rewards, self.rewards[-1:]]), color="k", lw=1.1, drawstyle="steps-post",
                gid="real", zorder=5)
        self._markers(ax, self.rewards)
        _limits(ax, heads)
        ax.set_ylabel("reward")

    # ------------------------------------------------------------ projections
    def _projections(self, ax, pick, loc_key, scale_key, offset: int) -> None:
        step = self.projection[PROJECTION_STEP].reshape(self.T)
        judged = (step >= 0).nonzero().squeeze(-1).tolist()
        steps = int(torch.isfinite(self.projection[loc_key][step >= 0][..., 0]).sum()) if judged else 0
        overlap = max(1.0, steps / self.T)  # re-projections covering one time step, on average
        line_alpha, band_alpha = min(0.9, 3.0 / overlap), min(0.07, 0.3 / overlap)
        for t in judged:
            start, loc, scale = pick(self.projection[loc_key][t].float(), self.projection[scale_key][t].float(), t)
            keep = torch.isfinite(loc)
            loc, scale = loc[keep], scale[keep]
            if loc.numel() == 0:
                continue
            color = "tab:red" if self.replan[t] else "tab:green"
            x = torch.arange(t + offset, t + offset + loc.numel())
            if start is not None:  # a state: from the real state at t
                xs, ys = torch.cat([torch.tensor([t]), x]), torch.cat([start.reshape(1), loc])
            else:  # a reward: steps over [t + j, t + j + 1)
                xs, ys = torch.cat([x, x[-1:] + 1]), torch.cat([loc, loc[-1:]])
            ax.plot(xs, ys, color=color, lw=0.9, ls=":", drawstyle="default" if start is not None else "steps-post",
                    alpha=line_alpha, gid=f"projection:{t}", zorder=7)
            if loc.numel() <= 2:
                ax.errorbar(x + (0 if start is not None else 0.5), loc, yerr=2 * scale, fmt="o", ms=3, color=color,
                            elinewidth=0.8, capsize=1.5, gid=f"projection-bar:{t}", zorder=7)
            else:
                ax.fill_between(x, loc - 2 * scale, loc + 2 * scale, color=color, alpha=band_alpha, lw=0,
                                gid=f"projection-band:{t}")

    # ---------------------------------------------------------------- markers
    def _markers(self, ax, values: torch.Tensor) -> None:
        t = torch.arange(self.T)
        forced = self.replan & torch.isnan(self.score)
        gate = self.replan & ~torch.isnan(self.score)
        ms = self.style["marker"]
        ax.plot(t[gate], values[gate], ls="none", marker="v", ms=ms, color="tab:red", mec="k", mew=0.4,
                gid="replan:gate", zorder=6)
        ax.plot(t[forced], values[forced], ls="none", marker="o", ms=ms + 1, mfc="none", mec="0.2", mew=1.0,
                gid="replan:forced", zorder=6)
        if bool(self.refresh.any()):
            ax.plot(t[self.refresh], values[self.refresh], ls="none", marker="D", ms=max(ms - 1, 2),
                    color="tab:orange", mec="k", mew=0.3, gid="refresh", zorder=6)

    # ------------------------------------------------------------------ score
    def score_panel(self, ax, threshold: float | None) -> None:
        t = torch.arange(self.T)
        judged = ~torch.isnan(self.score)
        finite = judged & torch.isfinite(self.score)
        kept, refused = finite & ~self.replan, finite & self.replan
        ax.plot(t[kept], self.score[kept], ls="none", marker=".", ms=4, color="tab:green", gid="score:kept")
        ax.plot(t[refused], self.score[refused], ls="none", marker="x", ms=4, color="tab:red", gid="score:replan")
        values = self.score[finite]
        if threshold is not None and math.isfinite(float(threshold)):
            ax.axhline(float(threshold), color="0.3", ls="--", lw=0.9, gid="threshold")
            values = torch.cat([values, torch.tensor([float(threshold)])])
        if values.numel():  # a log axis where the scores span decades, symmetric log where some are <= 0
            positive, top = values[values > 0], float(values.abs().max())
            if positive.numel() == values.numel() and top > 20 * float(positive.min()):
                ax.set_yscale("log")
            elif positive.numel() < values.numel() and positive.numel() and top > 100 * float(positive.min()):
                ax.set_yscale("symlog", linthresh=max(float(positive.min()), 1e-6 * top))
        infinite = judged & ~torch.isfinite(self.score)
        if bool(infinite.any()):  # a non-finite step scores inf: marked on the top edge
            ax.plot(t[infinite], [1.0] * int(infinite.sum()), ls="none", marker="^", ms=5, color="tab:red",
                    transform=ax.get_xaxis_transform(), clip_on=False, gid="score:inf")
        ax.set_ylabel("gate score")
        ax.grid(alpha=0.3, which="major")


def _legend(ax, has_projection: bool, threshold, has_refresh: bool = False) -> None:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Line2D([], [], color="k", lw=1.1, label="real"),
               Line2D([], [], color="C0", lw=2.2, label="plan acted on (mean), until the next replan"),
               Patch(color="C0", alpha=0.22, label="plan ± 2σ"),
               Line2D([], [], color="C0", lw=0.7, ls="--", alpha=0.6, label="plan beyond the next replan"),
               Line2D([], [], ls="none", marker="v", color="tab:red", mec="k", label="replan (gate refused the plan)"),
               Line2D([], [], ls="none", marker="o", mfc="none", mec="0.3", label="replan (forced: start / used up)")]
    if has_refresh:
        handles.append(Line2D([], [], ls="none", marker="D", color="tab:orange", mec="k",
                              label="refresh (cheap re-optimisation of the kept plan)"))
    if has_projection:
        handles += [Line2D([], [], color="tab:green", ls=":", marker="o", ms=3, label="re-projection, plan kept"),
                    Line2D([], [], color="tab:red", ls=":", marker="o", ms=3, label="re-projection, plan dropped")]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0), borderaxespad=0.0)


def _save(fig, path) -> None:
    if path is not None:
        save_figure(fig, path, dpi=110, tight=False, bbox_inches="tight")


def plot_plan_against_reality(rollout_td, *, dims: Sequence[int] | Sequence[tuple[int, str]] | int | None = None,
                              dim_names: Sequence[str] | None = None, path: str | os.PathLike | None = None,
                              title: str = "", task: str | None = None, threshold: float | None = None,
                              projections: bool = True, xlim: tuple[float, float] | None = None):
    """The picture of one episode: plans, re-projections and replans against the real trajectory, and the gate's score.

    Args:
        rollout_td: the rollout ``[T]`` of one env driven by a
            :class:`~torchrl_aui.gated.GatedPlanner` (default keys of
            :mod:`torchrl_aui.keys`), optionally with the
            :data:`PROJECTION_KEYS`.
        dims: the state dims to draw, one panel each: indices, or
            ``(index, name)`` pairs; default: ``task``'s in :data:`TASK_DIMS`,
            else the first two (:func:`default_dims`).
        dim_names: the panels' names, one per dim (default ``"state dim d"``
            or the pairs' names).
        path: where to save the figure (PNG by its suffix); None: not saved.
        title: the figure's title.
        task: the task's name, for the default ``dims``.
        threshold: drawn as a line on the score panel (the gate's ``beta`` /
            ``n`` / ...; the rollout does not hold it).
        projections: draw the re-projections when the rollout holds them.
        xlim: the time range to show (all steps by default).

    Returns:
        The :class:`matplotlib.figure.Figure`: one axis per dim, then the
        reward's, then the score's (``fig.axes[:len(dims) + 2]``).

    Raises:
        KeyError: a key the figure needs is missing; the message names it.
        ValueError: the rollout is not one episode ``[T]``, a dim is out of
            range of the observation, or ``dim_names`` does not match ``dims``.
    """
    episode = _Episode(rollout_td)
    if dims is None and task is not None:
        dims = default_dims(task, episode.states.shape[-1])
    chosen = _dims(rollout_td, dims, dim_names)
    rows = len(chosen) + 2
    fig = new_figure((12, 2.1 * rows + 0.6))
    axes = fig.subplots(rows, 1, sharex=True, gridspec_kw={"height_ratios": [1.0] * (rows - 1) + [0.75]})
    for ax, (d, name) in zip(axes, chosen):
        episode.state_panel(ax, d, name, projections)
    episode.reward_panel(axes[-2], projections)
    episode.score_panel(axes[-1], threshold)
    for ax in axes[:-1]:
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("env step")
    axes[-1].set_xlim(*(xlim if xlim is not None else (-0.5, episode.T + 0.5)))
    _legend(axes[0], projections and episode.projection is not None, threshold, bool(episode.refresh.any()))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return fig


def plot_plan_overview(rollouts: Mapping[str, object], *, dim: int | tuple[int, str] | None = None,
                       task: str | None = None, path: str | os.PathLike | None = None, title: str = "",
                       thresholds: Mapping[str, float] | None = None, projections: bool = True,
                       xlim: tuple[float, float] | None = None):
    """Several episodes side by side: per rollout (``{label: td}``), one state dim's panel, the reward's, the score's.

    Drawn as :func:`plot_plan_against_reality` draws them, one column per
    rollout; ``dim`` defaults to the first of ``task``'s :func:`default_dims`;
    ``thresholds`` gives a label's threshold line.
    """
    if not rollouts:
        raise ValueError("plot_plan_overview needs at least one rollout")
    fig = new_figure((4.6 * len(rollouts), 7.0))
    axes = fig.subplots(3, len(rollouts), sharex=True, squeeze=False,
                        gridspec_kw={"height_ratios": [1.0, 0.7, 0.6]})
    for col, (label, td) in enumerate(rollouts.items()):
        episode = _Episode(td)
        pick = dim if dim is not None else default_dims(task, episode.states.shape[-1])[0]
        (d, name), = _dims(td, [pick], None)
        episode.state_panel(axes[0, col], d, name, projections)
        episode.reward_panel(axes[1, col], projections)
        episode.score_panel(axes[2, col], (thresholds or {}).get(label))
        axes[0, col].set_title(label, fontsize=9)
        for ax in axes[:2, col]:
            ax.grid(alpha=0.3)
        axes[2, col].set_xlabel("env step")
        axes[2, col].set_xlim(*(xlim if xlim is not None else (-0.5, episode.T + 0.5)))
        if col:
            for ax in axes[:, col]:
                ax.set_ylabel("")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return fig
