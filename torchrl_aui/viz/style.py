"""The one plotting style: a :class:`matplotlib.figure.Figure` per picture, never pyplot's global state."""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["new_figure", "save_figure"]


def new_figure(size: tuple[float, float]):
    """A figure of ``size`` inches that belongs to no pyplot window (safe in workers and without a display).

    Examples:
        >>> fig = new_figure((4, 3))
        >>> ax = fig.subplots()
        >>> fig.get_size_inches().tolist()
        [4.0, 3.0]
    """
    from matplotlib.figure import Figure

    return Figure(figsize=size)


def save_figure(fig, path: str | os.PathLike, *, dpi: int = 120, tight: bool = True, **savefig) -> Path:
    """Writes ``fig`` to ``path`` (its folder made), laid out tightly first; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi, **savefig)
    return path
