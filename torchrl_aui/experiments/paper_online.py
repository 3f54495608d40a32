"""The paper's Experiment II numbers (online training), beside ours in :func:`~torchrl_aui.experiments.exp2_report`.

Table "online results" of the paper: 3 runs per method; Cartpole (CP) 60
episodes, Reacher (RE) and Pusher (PU) 150, HalfCheetah (HC) 400. Rows are
keyed by our labels (:func:`~torchrl_aui.gates.gate_label`), values in the
order of :data:`PAPER_ONLINE_COLUMNS`.

The online table names N-Skip by its period, not by the steps skipped:
its NSKIP2 replans 50 %, NSKIP3 33 % and NSKIP4 25 % of the steps (its
RcPer@Max column and text say so), where the appendix tables of
Experiment I, and our ``nskip:n``, count the skipped steps (NSKIP1 is 50 %).
So the paper's online NSKIP(k) is keyed here by our ``NSKIP{k-1}``.

Examples:
    >>> paper_online_row("pets_cartpole", "NSKIP3")["paper RcPer@Max"]  # the paper's online NSKIP4
    0.25
    >>> paper_online_row("pets_reacher", "FUT01β16")["paper Rw"]
    -35.79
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
        "NSKIP2": (180.78, 0.3350, 59, 20.10),  # the paper's NSKIP3
        "NSKIP3": (180.65, 0.2500, 58, 14.75),  # the paper's NSKIP4
        "BICHO10β64": (180.90, 0.1475, 58, 6.72),
        "FUT01β4": (180.15, 0.2567, 47, 10.53),
    },
    "pets_pusher": {
        "Baseline": (-47.94, 1.0, 142, 143.00),
        "NSKIP1": (-52.01, 0.5000, 143, 72.00),  # the paper's NSKIP2
        "NSKIP2": (-57.35, 0.3333, 147, 49.33),  # the paper's NSKIP3
        "BICHO10β2": (-49.03, 0.1733, 136, 24.61),
        "FUT01β2": (-52.84, 0.4956, 135, 67.31),
    },
    "pets_reacher": {
        "Baseline": (-33.57, 1.0, 70, 71.00),
        "NSKIP1": (-34.40, 0.5000, 82, 41.50),  # the paper's NSKIP2
        "NSKIP2": (-34.22, 0.3333, 72, 24.33),  # the paper's NSKIP3
        "BICHO10β512": (-37.74, 0.4822, 95, 28.08),
        "FUT01β16": (-35.79, 0.1333, 91, 12.64),
    },
    "pets_halfcheetah": {
        "Baseline": (22491.99, 1.0, 372, 373.00),
        "NSKIP1": (6266.18, 0.5000, 77, 39.00),  # the paper's NSKIP2
        "BICHO05β0.05": (18323.85, 0.8305, 384, 310.31),
        "BICHO10β0.05": (20787.05, 0.8640, 294, 254.11),
        "FUT01β0.1": (12605.52, 0.5830, 259, 153.11),
    },
}
"""``{task: {label: values}}``: the paper's rows by task name and our row label."""


def paper_online_row(task: str, label: str) -> dict[str, float | None]:
    """The paper's columns for ``label`` on ``task``: ``None`` each where the paper has no such row."""
    values = PAPER_ONLINE.get(task, {}).get(label)
    return dict(zip(PAPER_ONLINE_COLUMNS, values)) if values else dict.fromkeys(PAPER_ONLINE_COLUMNS)
