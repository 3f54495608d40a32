"""Small matplotlib helpers for the example and benchmark scripts."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence


def plot_rewards(runs: Mapping[str, Sequence[dict]], path, *, title: str = "", x: str = "iteration",
                 threshold: float | None = None):
    """Episode reward against ``x`` (a metrics column), one line per run; saves a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, rows in runs.items():
        ax.plot([r[x] for r in rows], [r["episode_reward"] for r in rows], marker="o", ms=3, label=label)
    if threshold is not None:
        ax.axhline(threshold, color="gray", ls="--", lw=1, label=f"target {threshold:g}")
    ax.set_xlabel({"iteration": "episode (0 = random)", "wall_time": "wall time [s]"}.get(x, x))
    ax.set_ylabel("episode reward")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
