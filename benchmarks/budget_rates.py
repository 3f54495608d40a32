"""The replanning rate against the training episode: a fixed threshold against a budget, one panel per task.

    python benchmarks/budget_rates.py --out docs/results/budget_online/rates.png \\
        --panel Cartpole runs/budget_cartpole_gates:SPREAD0.065 runs/budget_cartpole_gates:SPREAD@0.2 \\
        --panel Reacher docs/results/exp2_reacher/runs:SPREAD0.213 runs/budget_reacher:SPREAD@0.2

A ``--panel`` is a title, then ``FOLDER:LABEL`` items: the runs of method
``LABEL`` in a folder of Experiment II runs (``FOLDER/LABEL/seed<k>/metrics.csv``).
A label holding ``@`` is a budget, drawn solid with its target dotted; any
other is drawn dashed. Lines are the mean over seeds, bands the min-max.
"""
from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path

import numpy as np

from torchrl_aui.viz.style import new_figure, save_figure


def rates(folder: Path, label: str) -> np.ndarray:
    """``[seeds, planner episodes]`` replanning rates of one method (runs cut to the shortest)."""
    runs = []
    for path in sorted((folder / label).glob("seed*/metrics.csv")):
        with open(path) as f:
            rows = list(csv.DictReader(f))[1:]
        runs.append([float(r["replans"]) / float(r["steps"]) for r in rows])
    if not runs:
        raise SystemExit(f"no runs of {label} in {folder}")
    n = min(len(r) for r in runs)
    return np.array([r[:n] for r in runs])


def parse_panel(items: list[str]) -> tuple[str, list[tuple[Path, str]]]:
    """``[title, "folder:label", ...]`` -> ``(title, [(folder, label), ...])``."""
    lines = []
    for item in items[1:]:
        folder, sep, label = item.rpartition(":")
        if not sep or not folder or not label:
            raise SystemExit(f"panel {items[0]!r}: {item!r} is not FOLDER:LABEL")
        lines.append((Path(folder), label))
    return items[0], lines


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--panel", nargs="+", action="append", required=True, metavar="ITEM")
    p.add_argument("--out", required=True)
    return p


def main(argv=None) -> Path:
    args = build_parser().parse_args(argv)
    panels = [parse_panel(items) for items in args.panel]
    fig = new_figure((5 * len(panels), 4))
    axes = fig.subplots(1, len(panels), squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels):
        for i, (folder, label) in enumerate(lines):
            r = rates(folder, label)
            x = np.arange(1, r.shape[1] + 1)
            budget = re.search(r"@(\d*\.?\d+)", label)
            ax.plot(x, r.mean(0) * 100, color=f"C{i}", ls="-" if budget else "--", marker="o", ms=3,
                    label=f"{label} ({r.shape[0]} seeds)")
            ax.fill_between(x, r.min(0) * 100, r.max(0) * 100, color=f"C{i}", alpha=0.12)
            if budget:
                ax.axhline(float(budget.group(1)) * 100, color=f"C{i}", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_yticks([2, 5, 10, 20, 50, 100])
        ax.set_yticklabels(["2", "5", "10", "20", "50", "100"])
        ax.set_xlabel("planner episode")
        ax.set_ylabel("replanning rate [% of the episode's steps]")
        ax.set_title(title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    out = save_figure(fig, args.out)
    print(out)
    return out


if __name__ == "__main__":
    main()
