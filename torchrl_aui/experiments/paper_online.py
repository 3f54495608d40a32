"""The paper's Experiment II numbers (online training), beside ours in :func:`~torchrl_aui.experiments.exp2_report`.

Table "online results" of the paper, CP (Cartpole) block: 60 episodes, 3
runs. Rows are keyed by our labels (:func:`~torchrl_aui.gates.gate_label`),
values in the order of :data:`PAPER_ONLINE_COLUMNS`.

Examples:
    >>> paper_online_row("pets_cartpole", "NSKIP3")["paper RcPer@Max"]
    0.335
    >>> paper_online_row("pets_cartpole", "FSA0.50")["paper Rw"] is None
    True
"""
from __future__ import annotations

__all__ = ["PAPER_ONLINE", "PAPER_ONLINE_COLUMNS", "paper_online_row"]

PAPER_ONLINE_COLUMNS = ("paper Rw", "paper RcPer@Max", "paper EpN@Max", "paper RelEp#@Max")
"""The paper's columns: reward, replanning rate, episode count and relative episode count at the best episode."""

PAPER_ONLINE: dict[str, dict[str, tuple[float, float, int, float]]] = {
    "pets_cartpole": {
        "Baseline": (181.68, 1.0, 57, 58.00),
        "NSKIP3": (180.78, 0.3350, 59, 20.10),
        "NSKIP4": (180.65, 0.2500, 58, 14.75),
        "BICHO10β64": (180.90, 0.1475, 58, 6.72),
        "FUT01β4": (180.15, 0.2567, 47, 10.53),
    },
}
"""``{task: {label: values}}``: the paper's rows by task name and our row label."""


def paper_online_row(task: str, label: str) -> dict[str, float | None]:
    """The paper's columns for ``label`` on ``task``: ``None`` each where the paper has no such row."""
    values = PAPER_ONLINE.get(task, {}).get(label)
    return dict(zip(PAPER_ONLINE_COLUMNS, values)) if values else dict.fromkeys(PAPER_ONLINE_COLUMNS)
