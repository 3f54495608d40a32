"""Pick a gate's threshold for a target replanning rate from scores seen on rollouts.

These are the pure parts of calibration; the search that runs rollouts is
:func:`torchrl_aui.experiments.calibrate_threshold`, which sits above the
gated planner.
"""
from __future__ import annotations

import math
from typing import Iterable

import torch

__all__ = ["pooled_threshold", "threshold_for_rate"]


def threshold_for_rate(scores: torch.Tensor, forced: int, steps: int, target: float,
                       strict: bool) -> float:
    """Score threshold that would have replanned ``target * steps`` of ``steps`` steps.

    ``forced`` steps replan whatever the threshold; the others replan when
    their finite-or-inf ``scores`` exceed it (reach it, if ``strict``). Assumes
    the scores would not move with the threshold, which
    :func:`~torchrl_aui.experiments.calibrate_threshold` corrects by iterating.

    Examples:
        >>> import torch
        >>> threshold_for_rate(torch.tensor([1.0, 2.0, 3.0, 4.0]), forced=1, steps=5, target=0.6,
        ...                    strict=False)
        2.0
    """
    scores = scores[~torch.isnan(scores)].sort().values
    m = scores.numel()
    want = round(target * steps) - forced
    if m == 0:
        return float("nan")
    if want <= 0:
        top = float(scores[-1])
        return math.nextafter(top, math.inf) if strict and math.isfinite(top) else top
    if want >= m:
        low = float(scores[0])
        return math.nextafter(low, -math.inf) if not strict else low
    value = float(scores[m - want - 1])
    return math.nextafter(value, math.inf) if strict else value


def pooled_threshold(points: Iterable[tuple[float, float]], target: float) -> tuple[float, float]:
    """The measured threshold whose rate, on a monotone fit of all the points, is closest to ``target``.

    ``points`` are ``(threshold, rate)`` pairs measured on the same
    calibration episodes, e.g. the histories of several
    :func:`~torchrl_aui.experiments.calibrate_threshold` searches of one gate family. A looser
    threshold never replans more in expectation, but a measured rate can be
    out of order: a threshold that makes an episode fail may replan as often
    as a stricter one that does not. The rates are fitted by a non-increasing
    step function (``scipy.optimize.isotonic_regression``, each point
    weighted equally) and the threshold whose fitted rate is closest to
    ``target`` is returned with that fitted rate; a tie goes to the stricter
    (smaller) threshold.

    Examples:
        >>> pooled_threshold([(0.9, 0.21), (0.95, 0.15), (0.97, 0.12), (0.98, 0.17), (0.99, 0.12)], 0.15)
        (0.95, 0.15)
    """
    pts = sorted((float(t), float(r)) for t, r in points)
    if not pts:
        raise ValueError("pooled_threshold: got no (threshold, rate) points")
    from scipy.optimize import isotonic_regression

    rates = isotonic_regression([r for _, r in pts], increasing=False).x
    fitted = [(t, float(r)) for (t, _), r in zip(pts, rates)]
    threshold, rate = min(fitted, key=lambda tr: (abs(tr[1] - target), tr[0]))
    return threshold, rate
