"""The figure of a gate comparison: rewards against the replanning rate, and each gate's paired difference from N-Skip."""
from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Mapping, Sequence

from .style import new_figure, save_figure

__all__ = ["plot_versus_nskip", "DIFF_LINEAR", "PAPER_SCALE"]

DIFF_LINEAR = 5.0
"""The differences panel is linear within this many reward units of 0 and logarithmic beyond."""

PAPER_SCALE = 3.0
"""The paper's rewards get an axis of their own when their largest magnitude is this many times ours or more."""

_RATE_TICKS = (5, 10, 15, 20, 30, 40, 50, 100)
_DIFF_TICKS = (-300, -100, -30, -10, -5, -2, 0, 2, 5, 10, 30, 100)


def _families(rows: Sequence[Mapping]) -> dict[str, list[Mapping]]:
    """The non-baseline rows by method, each family sorted by replanning rate."""
    families = defaultdict(list)
    for r in rows:
        if r["method"] != "baseline":
            families[r["method"]].append(r)
    return {fam: sorted(rs, key=lambda r: r["replan_rate"]) for fam, rs in families.items()}


def _rate_axis(ax) -> None:
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_xticks(list(_RATE_TICKS))
    ax.set_xticklabels([str(t) for t in _RATE_TICKS])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("replanning rate [% of steps] (log)")
    ax.grid(alpha=0.3)


def _style(fam: str, n: int) -> dict:
    fixed, budget = fam.endswith("(fixed)"), fam.endswith("(budget)")
    return {"marker": "*" if fixed else "D" if budget else "o", "ms": 6 if fixed else 4, "capsize": 2,
            "ls": ("--" if budget else "-") if n > 1 else "none"}


def _paper_axis(ax, ours: Sequence[float], paper: Sequence[float]):
    """``ax``, or a twin on the right when the paper's rewards are :data:`PAPER_SCALE` times ours or more."""
    big = max((abs(v) for v in paper), default=0.0)
    if not ours or big < PAPER_SCALE * max(abs(v) for v in ours):
        return ax
    twin = ax.twinx()
    twin.set_ylabel("the paper's episode reward (dotted, this axis)", color="gray")
    twin.tick_params(axis="y", colors="gray")
    return twin


def _draw_rewards(ax, families, colors, nskip, paper_nskip, paper_rows, notes=()):
    """Our N-Skip curve and gate rows, then the paper's; returns the axes holding the paper's (``ax`` or its twin)."""
    ours = [y for _, y, _ in nskip] + [r["reward_mean"] for rs in families.values() for r in rs]
    pax = _paper_axis(ax, ours, [p[1] for p in paper_nskip] + [p[1] for pts in paper_rows.values() for p in pts])
    if nskip:
        x, y, s = zip(*sorted(nskip))
        ax.plot([v * 100 for v in x], y, "k--s", ms=4, label="N-Skip (ours)")
        ax.fill_between([v * 100 for v in x], [a - b for a, b in zip(y, s)], [a + b for a, b in zip(y, s)],
                        color="k", alpha=0.08)
    for fam, rs in families.items():
        ax.errorbar([r["replan_rate"] * 100 for r in rs], [r["reward_mean"] for r in rs],
                    yerr=[r["reward_std"] for r in rs], color=colors[fam], label=fam, **_style(fam, len(rs)))
    if paper_nskip:
        pts = sorted(paper_nskip)
        pax.plot([p[0] * 100 for p in pts], [p[1] for p in pts], ":", color="gray", marker="s", ms=3,
                 label="N-Skip (paper)")
    for (name, fam), pts in paper_rows.items():
        pts = sorted(pts)
        pax.plot([p[0] * 100 for p in pts], [p[1] for p in pts], ":P", ms=6, lw=1, color=colors[fam], mfc="none",
                 label=f"{name} (paper)")
    for text, rate, reward in notes:
        pax.annotate(text, (rate * 100, reward), fontsize=7, xytext=(4, -10), textcoords="offset points")
    _rate_axis(ax)
    ax.set_ylabel("episode reward (mean ± std over paired seeds)" + (", left axis" if pax is not ax else ""))
    return pax


def _draw_differences(ax, families, colors) -> None:
    from matplotlib.ticker import NullFormatter

    ax.axhline(0.0, color="k", lw=1, ls="--", label="N-Skip at the same rate")
    for fam, rs in families.items():
        rs = [r for r in rs if not math.isnan(r["diff_mean"])]
        if not rs:
            continue
        below = [r["diff_mean"] - r["diff_ci_low"] for r in rs]
        above = [r["diff_ci_high"] - r["diff_mean"] for r in rs]
        ax.errorbar([r["replan_rate"] * 100 for r in rs], [r["diff_mean"] for r in rs], yerr=[below, above],
                    color=colors[fam], label=fam, **_style(fam, len(rs)))
    _rate_axis(ax)
    ax.set_yscale("symlog", linthresh=DIFF_LINEAR)
    low, high = ax.get_ylim()
    ticks = [t for t in _DIFF_TICKS if low <= t <= high]
    ax.set_yticks(ticks)
    ax.set_yticklabels([f"{t:+d}" if t else "0" for t in ticks])
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_ylabel("reward minus N-Skip's at the same rate (paired, 95 % CI;\n"
                  f"linear within ±{DIFF_LINEAR:g}, log beyond)")


def plot_versus_nskip(rows: Sequence[Mapping], path: str | os.PathLike, *,
                      nskip: Sequence[tuple[float, float, float]] = (),
                      paper_nskip: Sequence[tuple[float, float]] = (),
                      paper_rows: Mapping[tuple[str, str], Sequence[tuple[float, float]]] | None = None,
                      notes: Sequence[tuple[str, float, float]] = (),
                      title: str = "gates at calibrated rates against N-Skip") -> Path:
    """Draws a comparison's table rows: reward against rate (left) and the paired difference from N-Skip (right).

    Args:
        rows: the comparison's rows (``method``, ``replan_rate``,
            ``reward_mean``, ``reward_std``, ``diff_mean``, ``diff_ci_low``,
            ``diff_ci_high``); a method is one curve, ``baseline`` is left out.
        path: the PNG to write.
        nskip: ``(rate, reward mean, reward std)`` of PETS and each N-Skip setting, our curve.
        paper_nskip: ``(rate, reward)`` of the paper's N-Skip rows. The
            paper's rows get a right-hand axis of their own when their
            rewards are :data:`PAPER_SCALE` times ours or more (HalfCheetah).
        paper_rows: ``{(paper name, method): [(rate, reward), ...]}``: the paper's
            rows of a gate family, drawn in ``method``'s colour.
        notes: ``(text, rate, reward)`` written beside a point (a paper row worth naming).
        title: the left panel's title.

    Examples:
        >>> import tempfile, pathlib
        >>> row = {"method": "spread", "replan_rate": 0.2, "reward_mean": 170.0, "reward_std": 2.0,
        ...        "diff_mean": 3.0, "diff_ci_low": 1.0, "diff_ci_high": 5.0}
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "reward_vs_rate.png"
        >>> plot_versus_nskip([row], path, nskip=[(1.0, 176.0, 1.0), (0.2, 167.0, 3.0)]).exists()
        True
    """
    families = _families(rows)
    colors = {fam: f"C{i % 10}" for i, fam in enumerate(families)}
    paper_rows = {key: pts for key, pts in (paper_rows or {}).items() if key[1] in colors}
    fig = new_figure((13, 5.2))
    axes = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    pax = _draw_rewards(axes[0], families, colors, nskip, paper_nskip, paper_rows, notes)
    _draw_differences(axes[1], families, colors)
    axes[0].set_title(title)
    handles, labels = axes[0].get_legend_handles_labels()
    if pax is not axes[0]:
        more = pax.get_legend_handles_labels()
        handles, labels = handles + more[0], labels + more[1]
    pax.legend(handles, labels, fontsize=6.5, loc="lower right")
    axes[1].set_title("paired difference from N-Skip (> 0: the gate is better)")
    return save_figure(fig, path)
