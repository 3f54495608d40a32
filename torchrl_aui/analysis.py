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

__all__ = ["EXP1_COLUMNS", "EXP2_COLUMNS", "exp1_row", "exp2_row", "skip_runs", "prediction_errors",
           "MissingRunsError"]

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
