"""Table and figures of Experiment II from the runs written by ``examples/exp2.py``.

    python examples/exp2_report.py --runs runs/exp2_cartpole --out docs/results/exp2_cartpole

Refuses to report over an incomplete set of runs: it names the missing or
unfinished (method, seed) runs instead of averaging what is there.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from torchrl_aui.analysis import EXP2_COLUMNS, MissingRunsError, exp2_row
from torchrl_aui.io import read_json

# Table "online results", CP block, of the paper (60 episodes, 3 runs).
PAPER_CP = {
    "Baseline": (181.68, 1.0, 57, 58.00), "NSKIP3": (180.78, 0.3350, 59, 20.10),
    "NSKIP4": (180.65, 0.2500, 58, 14.75), "BICHO10β64": (180.90, 0.1475, 58, 6.72),
    "FUT01β4": (180.15, 0.2567, 47, 10.53),
}
PAPER_COLUMNS = ("paper Rw", "paper RcPer@Max", "paper EpN@Max", "paper RelEp#@Max")


def read_runs(root: Path, methods: dict, seeds: list[int], episodes: int):
    """``{label: {seed: rows}}``; raises :class:`MissingRunsError` naming every incomplete run."""
    runs, missing = {}, []
    for label in methods:
        runs[label] = {}
        for seed in seeds:
            path = root / label / f"seed{seed}" / "metrics.csv"
            rows = []
            if path.exists():
                with open(path) as f:
                    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
            if len(rows) < episodes + 1:
                missing.append(f"{label} seed {seed} ({max(len(rows) - 1, 0)}/{episodes} planner episodes)")
            runs[label][seed] = rows[: episodes + 1]
    if missing:
        raise MissingRunsError("incomplete runs: " + "; ".join(missing))
    return runs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True)
    p.add_argument("--out", default=None, help="default: <runs>/report")
    p.add_argument("--baseline", default="Baseline")
    args = p.parse_args(argv)
    root = Path(args.runs)
    exp = read_json(root / "experiment.json", what="experiment description")
    out = Path(args.out or root / "report")
    out.mkdir(parents=True, exist_ok=True)
    try:
        runs = read_runs(root, exp["methods"], exp["seeds"], exp["episodes"])
    except MissingRunsError as err:
        sys.exit(f"exp2_report: {err}")
    base = runs[args.baseline]
    base_ep = float(np.mean([np.mean([r["iteration_time"] for r in rows[1:]]) for rows in base.values()]))
    base_plan = float(np.mean([sum(r["plan_time"] + r["gate_time"] for r in rows) for rows in base.values()]))

    def model_rows(by_seed):  # ensemble forward rows of planning + gating: compute, independent of load
        return float(np.mean([sum(r["plan_model_rows"] + r["gate_model_rows"] for r in rows)
                              for rows in by_seed.values()]))

    base_rows = model_rows(base)
    table = []
    for label, by_seed in runs.items():
        row = {"Method": label, **exp2_row(by_seed, base_ep)}
        row["plan vs baseline"] = row["plan time [s]"] / base_plan
        row["compute vs baseline"] = model_rows(by_seed) / base_rows
        paper = PAPER_CP.get(label) if exp["task"] == "pets_cartpole" else None
        row.update(dict(zip(PAPER_COLUMNS, paper)) if paper else {c: None for c in PAPER_COLUMNS})
        table.append(row)
    base_rw = next(r["Rw"] for r in table if r["Method"] == args.baseline)
    for row in table:
        row["Rw / baseline"] = row["Rw"] / base_rw
    cols = ["Method", *EXP2_COLUMNS, "plan vs baseline", "compute vs baseline", "Rw / baseline", *PAPER_COLUMNS]
    fmt = lambda v: "–" if v is None else (f"{v:.3f}" if isinstance(v, float) and abs(v) < 10 else  # noqa: E731
                                           f"{v:.1f}" if isinstance(v, float) else str(v))
    lines = [f"{exp['task']}, preset {exp['preset']}, {exp['episodes']} planner episodes, seeds {exp['seeds']}; "
             f"baseline mean iteration time {base_ep:.1f} s", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in table]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows({c: r[c] for c in cols} for r in table)
    plot(runs, base_ep, out, exp)
    print("\n".join(lines))


def plot(runs, base_ep, out: Path, exp):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 10), sharex=False)
    for label, by_seed in runs.items():
        rew = np.array([[r["episode_reward"] for r in rows] for rows in by_seed.values()])
        t = np.array([np.cumsum([r["iteration_time"] for r in rows]) for rows in by_seed.values()]) / base_ep
        rate = np.array([[r["replan_rate"] for r in rows] for rows in by_seed.values()])
        err = np.array([[r["pred_error"] for r in rows] for rows in by_seed.values()])
        x = t.mean(0)
        (line,) = axes[0].plot(x, rew.mean(0), marker="o", ms=3, label=label)
        axes[0].fill_between(x, rew.min(0), rew.max(0), color=line.get_color(), alpha=0.15)
        axes[0].axvline(x[-1], color=line.get_color(), ls=":", lw=1)
        ep = np.arange(rew.shape[1])
        axes[1].plot(ep[1:], rate.mean(0)[1:] * 100, marker="o", ms=3, label=label)
        axes[2].plot(ep[1:], err[:, 1:].mean(0), marker="o", ms=3, label=label)
    axes[0].set_xlabel("relative wall time [baseline episodes]")
    axes[0].set_ylabel("episode reward (mean, min-max band)")
    axes[1].set_xlabel("episode")
    axes[1].set_ylabel("replanning rate [%]")
    axes[2].set_xlabel("episode")
    axes[2].set_ylabel("mean ||s - ŝ|| of executed steps")
    axes[0].set_title(f"Experiment II, {exp['task']} ({exp['preset']} preset, {len(exp['seeds'])} seeds)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "exp2.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
