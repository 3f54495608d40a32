"""Threshold calibration: the search for the gate threshold that gives a target replanning rate.

:func:`calibrate_threshold` runs rollouts of a gated planner and moves one
gate hyper-parameter until the rate is reached; the per-run arithmetic is in
:mod:`torchrl_aui.gates.calibrate` (:func:`~torchrl_aui.gates.threshold_for_rate`,
:func:`~torchrl_aui.gates.pooled_threshold`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from ..gated import GatedPlanner
from ..gates import ReplanGate, threshold_for_rate

__all__ = ["CalibrationResult", "calibrate_threshold"]


@dataclass
class CalibrationResult:
    """Outcome of :func:`calibrate_threshold`.

    Attributes:
        threshold: the chosen value of the gate's hyper-parameter (``c``,
            ``beta`` or ``n``): the tried value whose rate came closest.
        rate: the replanning rate it achieved on its calibration rollouts.
        target: the rate asked for.
        history: ``(threshold, rate)`` for every run, in order.
    """

    threshold: float
    rate: float
    target: float
    history: list[tuple[float, float]] = field(default_factory=list)


def _secant(history: list[tuple[float, float]], target: float, proposal: float) -> float:
    """Refines ``proposal`` by the secant through the two latest runs, in log-threshold.

    The score quantiles of one run underestimate the move needed, because
    skipping more makes later plan steps (and their scores) more common;
    the rate measured at two thresholds shows how far it really moves. Used
    only when both thresholds are positive and the rate fell as the
    threshold rose (a noisy inversion keeps the quantile proposal); the step
    is capped at a factor 4.
    """
    if len(history) < 2:
        return proposal
    (t_a, r_a), (t_b, r_b) = history[-2], history[-1]
    if t_a <= 0 or t_b <= 0 or t_a == t_b or r_a == r_b:
        return proposal
    slope = (r_b - r_a) / (math.log(t_b) - math.log(t_a))
    if slope >= 0:
        return proposal
    step = (target - r_b) / slope
    return float(t_b * math.exp(max(min(step, math.log(4.0)), -math.log(4.0))))


def _run(env: EnvBase, policy, steps: int, episodes: int, gate: ReplanGate, seed: int | None) -> TensorDictBase:
    keys = gate.keys
    if seed is not None:
        env.set_seed(seed)
        torch.manual_seed(seed)
    out = []
    for _ in range(episodes):
        td = env.rollout(steps, policy=policy, break_when_any_done=True)
        out.append(td.select(keys["replan"], keys["score"]).reshape(-1))
    return torch.cat(out)


@torch.no_grad()
def calibrate_threshold(
    env: EnvBase,
    planner,
    gate_factory: Callable[[float], ReplanGate],
    target_rate: float,
    *,
    initial: float,
    steps: int = 200,
    episodes: int = 1,
    iterations: int = 5,
    tol: float = 0.02,
    seed: int | None = 0,
    on_run: Callable[[float, float], None] | None = None,
) -> CalibrationResult:
    """Finds the threshold of ``gate_factory(threshold)`` that replans ``target_rate`` of the steps.

    Each iteration runs ``episodes`` rollouts of at most ``steps`` steps with
    a :class:`~torchrl_aui.gated.GatedPlanner` of ``planner`` and the current
    gate, records the gate's scores and forced replans, and picks the score
    threshold that would have given the target rate on those scores
    (:func:`threshold_for_rate`), converted to the gate's hyper-parameter by
    :meth:`~torchrl_aui.gates.ReplanGate.threshold_from_score`. Since
    skipping more lets scores grow (plans age), it reruns with the new value
    until the achieved rate is within ``tol`` of the target or ``iterations``
    runs are spent. Every run reseeds ``env`` and torch with ``seed``, so
    all thresholds are tried on the same initial states: the rates of two
    runs then differ by the threshold alone, not by which episodes were
    drawn (a gate whose rate varies a lot between episodes, such as BICHO,
    otherwise sends the search back and forth); once a value too strict and one too loose are known, a
    proposal outside them is replaced by their midpoint. The best run is
    returned. Rates count every step, so the forced replans after resets and
    used-up plans bound what can be reached (at least ``1 / H``).

    Args:
        env: the env to calibrate on (it gets an ``InitTracker`` and the
            primer appended in place when it is a ``TransformedEnv``).
        planner: the :class:`~torchrl_aui.planners.CEMPlanner`.
        gate_factory: builds a gate from a threshold value, e.g.
            ``lambda c: CB(c)`` or ``lambda c: FSA(c).calibrate(errors)``.
        target_rate: the wanted fraction of steps that replan, in ``(0, 1]``.
        initial: the threshold of the first run.
        steps: maximum steps per rollout.
        episodes: rollouts per iteration.
        iterations: maximum number of runs.
        tol: accepted distance between achieved and target rate.
        seed: the seed of every run's episodes; ``None`` lets the runs draw
            new episodes from the env's and torch's current generators.
        on_run: called with ``(threshold, rate)`` after every run, e.g. to
            show progress.

    Returns:
        A :class:`CalibrationResult`.

    Examples:
        >>> import torch
        >>> from torchrl_aui import make_env
        >>> from torchrl_aui.factory import make_planner
        >>> from torchrl_aui.gates import NSkip
        >>> from torchrl_aui.experiments import calibrate_threshold
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> model = ProbabilisticEnsemble(4, 1, ensemble_size=1, hidden=8, num_layers=1)
        >>> planner = make_planner("pets_cartpole", model, population=8, elites=2, iterations=1,
        ...                        particles=1, plan_horizon=5)
        >>> result = calibrate_threshold(make_env("pets_cartpole", seed=0), planner,
        ...                              lambda n: NSkip(int(n)), 0.5, initial=0, steps=8, tol=0.0)
        >>> result.threshold, result.rate, result.history
        (1, 0.5, [(0, 1.0), (1, 0.5)])
    """
    if not 0.0 < target_rate <= 1.0:
        raise ValueError(f"target_rate must be in (0, 1], got {target_rate}")
    if steps < 1 or episodes < 1 or iterations < 1:
        raise ValueError("steps, episodes and iterations must be >= 1")
    gate = gate_factory(initial)
    if not isinstance(gate, ReplanGate):
        raise TypeError(f"gate_factory must return a ReplanGate, got {type(gate).__name__}")
    policy = GatedPlanner(planner, gate)
    env = policy.prepare_env(env)
    threshold = initial
    history: list[tuple[float, float]] = []
    strict_side, loose_side = -math.inf, math.inf
    for it in range(iterations):
        if it:
            gate = gate_factory(threshold)
            policy = GatedPlanner(planner, gate)
        data = _run(env, policy, steps, episodes, gate, seed)
        replan = data.get(gate.keys["replan"]).reshape(-1)
        score = data.get(gate.keys["score"]).reshape(-1).float()
        total = replan.numel()
        rate = float(replan.float().mean())
        history.append((threshold, rate))
        if on_run is not None:
            on_run(threshold, rate)
        if abs(rate - target_rate) <= tol:
            break
        if rate > target_rate:
            strict_side = max(strict_side, threshold)
        else:
            loose_side = min(loose_side, threshold)
        forced = int((replan & torch.isnan(score)).sum())
        value = threshold_for_rate(score, forced, total, target_rate, gate.strict)
        if math.isnan(value):
            break
        proposal = gate.threshold_from_score(value)
        if isinstance(proposal, float):
            proposal = _secant(history, target_rate, proposal)
        if not strict_side < proposal < loose_side and math.isfinite(strict_side) and math.isfinite(loose_side):
            proposal = type(proposal)((strict_side + loose_side) / 2)
        if any(proposal == t for t, _ in history):
            break
        threshold = proposal
    best_threshold, best_rate = min(history, key=lambda h: abs(h[1] - target_rate))
    return CalibrationResult(best_threshold, best_rate, target_rate, history)
