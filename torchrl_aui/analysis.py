"""The paper's table columns, computed from per-episode records.

Experiment I (pre-trained dynamics, appendix tables): :func:`exp1_row`.
Experiment II (online training): :func:`exp2_row`. Standard deviations are
population std (``ddof=0``), as numpy computes them.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from . import keys as K

__all__ = ["EXP1_COLUMNS", "EXP2_COLUMNS", "exp1_row", "exp2_row", "skip_runs", "step_marks", "prediction_errors",
           "MissingRunsError", "interpolate_reward", "mean_interval", "paired_vs_nskip", "paired_episodes",
           "relative_reward"]

EXP1_COLUMNS = ("Rw", "RwSTD", "Rc", "RcSTD", "RcPer", "i mean", "i STD", "RwMin", "RwMax", "wall [s]")
EXP2_COLUMNS = ("Rw", "RwSTD", "RcPer@Max", "EpN@Max", "RelEp#@Max", "RelPlan@Max", "RcPer", "plan time [s]", "wall [s]")


class MissingRunsError(ValueError):
    """A report was asked for over an incomplete set of runs."""


def prediction_errors(td) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(||s_{t+1} - plan.obs.loc[step]||, step)`` for every executed step of collected data ``[T]``.

    ``None`` when the data holds no plan (a random episode).
    """
    loc, step = td.get(K.PLAN_OBS_LOC, None), td.get(K.PLAN_STEP, None)
    if loc is None or step is None:
        return None
    step = step.reshape(-1).long()
    loc = loc.reshape(step.shape[0], *loc.shape[-2:])
    pred = loc.gather(1, step.view(-1, 1, 1).expand(-1, 1, loc.shape[-1])).squeeze(1)
    err = (td["next", "observation"].reshape(pred.shape) - pred).norm(dim=-1)
    return err, step


def step_marks(flags) -> str:
    """A per-step flag tensor as ``"0"``/``"1"`` per step, as the records write ``replanned`` and ``refreshed``.

    Examples:
        >>> step_marks(torch.tensor([[True], [False], [True]]))
        '101'
    """
    return "".join("1" if x else "0" for x in flags.reshape(-1).tolist())


def skip_runs(replanned: Sequence[bool]) -> list[int]:
    """Steps executed without replanning after each replan (the paper's ``i``)."""
    runs: list[int] = []
    for r in replanned:
        if r or not runs:
            runs.append(0)
        else:
            runs[-1] += 1
    return runs


def exp1_row(episodes: Sequence[Mapping]) -> dict[str, float]:
    """Appendix-table columns over the seeds of one setting.

    Each episode needs ``reward``, ``replans``, ``steps`` and ``i`` (mean of
    :func:`skip_runs`), optionally ``wall``.

    Examples:
        >>> row = exp1_row([{"reward": 10.0, "replans": 100, "steps": 200, "i": 1.0},
        ...                 {"reward": 12.0, "replans": 100, "steps": 200, "i": 1.0}])
        >>> row["Rw"], row["RwSTD"], row["RcPer"], row["RwMax"]
        (11.0, 1.0, 0.5, 12.0)
    """
    if not episodes:
        raise ValueError("exp1_row needs at least one episode")
    rw = np.array([e["reward"] for e in episodes], dtype=float)
    rc = np.array([e["replans"] for e in episodes], dtype=float)
    steps = np.array([e["steps"] for e in episodes], dtype=float)
    i = np.array([e["i"] for e in episodes], dtype=float)
    return {
        "Rw": float(rw.mean()), "RwSTD": float(rw.std()),
        "Rc": float(rc.mean()), "RcSTD": float(rc.std()),
        "RcPer": float((rc / steps).mean()),
        "i mean": float(i.mean()), "i STD": float(i.std()),
        "RwMin": float(rw.min()), "RwMax": float(rw.max()),
        "wall [s]": float(sum(e.get("wall", 0.0) for e in episodes)),
    }


def exp2_row(runs: Mapping[int, Sequence[Mapping]], baseline_episode_time: float,
             *, expected_seeds: Sequence[int] | None = None, expected_episodes: int | None = None) -> dict[str, float]:
    """Experiment II columns for one method over its seeds.

    ``runs`` maps seed -> metrics rows of :func:`torchrl_aui.training.train`
    (row 0 is the random episode). Per seed, the maximum planner-episode
    reward is found; ``RcPer@Max`` is that episode's replanning rate,
    ``EpN@Max`` its index, ``RelEp#@Max`` the wall time spent up to and
    including it (all parts: planning, gating, training, env, logging) in
    units of the baseline's mean iteration time, and ``RelPlan@Max`` the same
    for planning + gating time only. Values are means over seeds.

    Raises:
        MissingRunsError: when an expected seed or episode is missing.
    """
    if expected_seeds is not None:
        missing = sorted(set(expected_seeds) - set(runs))
        if missing:
            raise MissingRunsError(f"missing seeds {missing}")
    if expected_episodes is not None:
        short = {s: len(r) - 1 for s, r in runs.items() if len(r) - 1 < expected_episodes}
        if short:
            raise MissingRunsError(f"runs with fewer than {expected_episodes} planner episodes: {short}")
    if not runs:
        raise MissingRunsError("no runs")
    cols = {k: [] for k in ("Rw", "RcPer@Max", "EpN@Max", "RelEp#@Max", "RelPlan@Max", "RcPer", "plan", "wall")}
    for rows in runs.values():
        planned = list(rows[1:])
        if not planned:
            raise MissingRunsError("a run has no planner episode")
        best = max(range(len(planned)), key=lambda j: planned[j]["episode_reward"])
        upto = rows[: best + 2]
        cols["Rw"].append(planned[best]["episode_reward"])
        cols["RcPer@Max"].append(planned[best]["replan_rate"])
        cols["EpN@Max"].append(planned[best]["iteration"])
        cols["RelEp#@Max"].append(sum(r["iteration_time"] for r in upto) / baseline_episode_time)
        cols["RelPlan@Max"].append(sum(r["plan_time"] + r["gate_time"] for r in upto) / baseline_episode_time)
        cols["RcPer"].append(sum(r["replans"] for r in planned) / sum(r["steps"] for r in planned))
        cols["plan"].append(sum(r["plan_time"] + r["gate_time"] for r in rows))
        cols["wall"].append(sum(r["iteration_time"] for r in rows))
    mean = lambda v: float(np.mean(v)) if v else math.nan  # noqa: E731
    return {
        "Rw": mean(cols["Rw"]), "RwSTD": float(np.std(cols["Rw"])),
        "RcPer@Max": mean(cols["RcPer@Max"]), "EpN@Max": mean(cols["EpN@Max"]),
        "RelEp#@Max": mean(cols["RelEp#@Max"]), "RelPlan@Max": mean(cols["RelPlan@Max"]),
        "RcPer": mean(cols["RcPer"]), "plan time [s]": mean(cols["plan"]), "wall [s]": mean(cols["wall"]),
    }


def relative_reward(reward: float, reference: float) -> float:
    """``reward`` as a fraction of ``reference``, read for a cost where the reference is negative.

    Cartpole's rewards are positive and ``reward / reference`` says how much
    of it is kept. Reacher's and Pusher's are costs (negative), and their
    ratio grows as the reward gets worse; there the fraction is
    ``reference / reward``, so 0.95 means a cost 1/0.95 times the
    reference's. A non-negative reward against a negative reference is
    ``inf`` (better than any fraction).

    Examples:
        >>> relative_reward(171.0, 180.0)
        0.95
        >>> round(relative_reward(-50.0, -47.5), 3)
        0.95
        >>> relative_reward(1.0, -47.5)
        inf
    """
    if reference > 0:
        return reward / reference
    if reference < 0:
        return reference / reward if reward < 0 else math.inf
    raise ValueError("relative_reward needs a non-zero reference reward")


def interpolate_reward(curve: Sequence[tuple[float, float]], rate: float) -> float:
    """Reward at replanning ``rate`` on a piecewise-linear ``curve`` of ``(rate, reward)`` points.

    Used to put a gate and N-Skip at the same rate: N-Skip only reaches the
    rates ``1 / (n + 1)``, so a rate between two settings is read off the
    line through them. NaN outside the curve's range (no extrapolation).

    Examples:
        >>> interpolate_reward([(0.25, 170.0), (0.2, 160.0)], 0.225)
        165.0
        >>> interpolate_reward([(0.25, 170.0), (0.2, 160.0)], 0.1)
        nan
    """
    pts = sorted(curve)
    rates = [r for r, _ in pts]
    if not pts or not rates[0] <= rate <= rates[-1]:
        return math.nan
    return float(np.interp(rate, rates, [w for _, w in pts]))


def paired_vs_nskip(method: Sequence[Mapping], nskip: Sequence[Mapping], *, confidence: float = 0.95) -> dict:
    """A method against N-Skip at the method's mean replanning rate, paired by seed.

    ``method`` and ``nskip`` are episode records with ``seed``, ``reward``,
    ``replans`` and ``steps`` (``nskip`` holds several N-Skip settings on the
    same seeds). For every seed of ``method``, N-Skip's reward on that seed is
    interpolated (:func:`interpolate_reward`) at the method's mean rate over
    all its seeds, so that both spend the same planning compute on average;
    the difference is the method's reward minus that. The interval is
    Student's t over the seeds' differences.

    Returns:
        ``seeds``, ``replan_rate``, ``reward_mean``, ``reward_std``,
        ``nskip_reward_mean``, ``diff_mean``, ``diff_ci_low``,
        ``diff_ci_high``, ``diffs`` (the per-seed differences, in the order
        of ``method``) and ``nskip_between`` (the two N-Skip rates the
        comparison interpolates between, equal when it hits one); NaN
        differences when the rate lies outside N-Skip's range.

    Raises:
        MissingRunsError: a seed of ``method`` has fewer than one N-Skip episode.

    Examples:
        >>> nskip = [{"seed": s, "reward": w, "replans": rc, "steps": 200}
        ...          for s in (0, 1) for rc, w in ((50, 170.0), (40, 160.0))]
        >>> gate = [{"seed": 0, "reward": 171.0, "replans": 45, "steps": 200},
        ...         {"seed": 1, "reward": 169.0, "replans": 45, "steps": 200}]
        >>> out = paired_vs_nskip(gate, nskip)
        >>> out["replan_rate"], out["nskip_reward_mean"], out["diff_mean"]
        (0.225, 165.0, 5.0)
    """
    if not method:
        raise ValueError("paired_vs_nskip needs at least one episode of the method")
    rate = float(np.mean([e["replans"] / e["steps"] for e in method]))
    curves: dict = {}
    for e in nskip:
        curves.setdefault(e["seed"], []).append((e["replans"] / e["steps"], e["reward"]))
    missing = sorted({e["seed"] for e in method} - set(curves))
    if missing:
        raise MissingRunsError(f"no N-Skip episodes for seeds {missing}")
    rewards = np.array([e["reward"] for e in method], dtype=float)
    base = np.array([interpolate_reward(curves[e["seed"]], rate) for e in method])
    diff = rewards - base
    n = len(diff)
    mean, low, high = mean_interval(diff, confidence)
    all_rates = sorted({round(r, 6) for c in curves.values() for r, _ in c})
    below = max((r for r in all_rates if r <= rate + 1e-9), default=math.nan)
    above = min((r for r in all_rates if r >= rate - 1e-9), default=math.nan)
    return {
        "seeds": n, "replan_rate": rate,
        "reward_mean": float(rewards.mean()), "reward_std": float(rewards.std()),
        "nskip_reward_mean": float(base.mean()), "diff_mean": mean,
        "diff_ci_low": low, "diff_ci_high": high, "diffs": diff.tolist(),
        "nskip_between": (below, above),
    }


def mean_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of ``values`` and its Student's t interval.

    The bounds are NaN with fewer than two values or a value that is not
    finite; the mean is NaN without values.

    Examples:
        >>> tuple(round(x, 3) for x in mean_interval([1.0, 2.0, 3.0]))
        (2.0, -0.484, 4.484)
        >>> mean_interval([5.0])
        (5.0, nan, nan)
    """
    from scipy import stats

    d = np.asarray(values, dtype=float).reshape(-1)
    n = len(d)
    mean = float(d.mean()) if n else math.nan
    if n < 2 or not np.isfinite(d).all():
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * d.std(ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half


def paired_episodes(runs: Mapping[int, Sequence[Mapping]], baseline: Mapping[int, Sequence[Mapping]], *,
                    first: int, confidence: float = 0.95) -> dict[str, float]:
    """Mean planner-episode reward from episode ``first`` on, and its difference from ``baseline``'s, paired.

    ``runs`` and ``baseline`` map seed -> metrics rows of
    :func:`torchrl_aui.training.train` (row ``k`` is episode ``k``, 0 the
    random one). The trainer seeds episode ``k`` of run seed ``s`` from
    ``(s, k)`` alone, so both methods meet the same start state and goal there
    and the pair's difference is the method's, not the episode's. The pairs
    are every (seed, episode) with ``first <= k`` that both have; the
    interval is Student's t over them. It treats the episodes as independent,
    which they are not quite (a seed's episodes share its model's history),
    so it is narrower than one over seeds alone.

    Returns:
        ``pairs``, ``reward_mean`` (the method's, over the pairs),
        ``diff_mean``, ``diff_ci_low``, ``diff_ci_high`` (NaN with fewer
        than two pairs).

    Examples:
        >>> rows = lambda *r: [{"episode_reward": x} for x in (0.0, *r)]
        >>> out = paired_episodes({0: rows(5.0, 7.0, 9.0)}, {0: rows(5.0, 6.0, 7.0)}, first=2)
        >>> out["pairs"], out["reward_mean"], out["diff_mean"]
        (2, 8.0, 1.5)
    """
    if first < 1:
        raise ValueError(f"first must be a planner episode (>= 1), got {first}")
    diffs, rewards = [], []
    for seed, rows in runs.items():
        base = baseline.get(seed, ())
        for k in range(first, min(len(rows), len(base))):
            rewards.append(rows[k]["episode_reward"])
            diffs.append(rows[k]["episode_reward"] - base[k]["episode_reward"])
    n = len(diffs)
    if not n:
        raise MissingRunsError(f"no episode pairs from episode {first} on")
    mean, low, high = mean_interval(diffs, confidence)
    return {"pairs": n, "reward_mean": float(np.mean(rewards)), "diff_mean": mean,
            "diff_ci_low": low, "diff_ci_high": high}

