"""The one markdown table writer of the experiments' reports."""
from __future__ import annotations

from typing import Any, Callable, Iterable, Sequence

__all__ = ["markdown_table"]


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]], fmt: Callable[[Any], str] = str) -> str:
    """A GitHub markdown table: ``header``, then one line per row, each cell written by ``fmt``.

    Examples:
        >>> print(markdown_table(["gate", "rate"], [["FSA", 0.21], ["N-Skip", 0.2]], fmt=lambda v: f"{v}"), end="")
        | gate | rate |
        |---|---|
        | FSA | 0.21 |
        | N-Skip | 0.2 |
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"
