"""Small matplotlib helpers for the example and benchmark scripts."""
from __future__ import annotations

from typing import Mapping, Sequence

from .style import new_figure, save_figure


def plot_rewards(runs: Mapping[str, Sequence[dict]], path, *, title: str = "", x: str = "iteration",
                 threshold: float | None = None):
    """Episode reward against ``x`` (a metrics column), one line per run; saves a PNG."""
    fig = new_figure((6, 4))
    ax = fig.subplots()
    for label, rows in runs.items():
        ax.plot([r[x] for r in rows], [r["episode_reward"] for r in rows], marker="o", ms=3, label=label)
    if threshold is not None:
        ax.axhline(threshold, color="gray", ls="--", lw=1, label=f"target {threshold:g}")
    ax.set_xlabel({"iteration": "episode (0 = random)", "wall_time": "wall time [s]"}.get(x, x))
    ax.set_ylabel("episode reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path)
    return path
