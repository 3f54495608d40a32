"""Reward per step against the age of the plan acted on: where a kept plan stops paying, and who acts on old plans.

    python benchmarks/plan_age.py --episodes runs/hc_exp1/episodes.jsonl --out docs/results/halfcheetah/plan_age
    python benchmarks/plan_age.py --runs runs/hc_exp2 --from-episode 10 --to-episode 18 --out runs/hc_exp2/plan_age

Reads the scored episodes of an Experiment I log (``torchrl-aui exp1`` or
``compare``: each record's ``replanned`` marks and per-step ``rewards``),
or with ``--runs`` the planner episodes of online runs (``torchrl-aui
exp2``'s ``<runs>/<method>/seed<k>/``, or ``train``'s ``<runs>/seed<k>/``):
each run's ``decisions.jsonl`` marks and the rewards of the real steps in
its ``checkpoint.pt`` buffer.
A step's plan age is the number of steps since the plan it acts on was
made: 0 on a replanning step, 1 on the next kept step, and so on. For every
method (label), over all its seeds:

* the share of its steps in each age bin of ``--bins`` (a schedule such as
  N-Skip(3) acts at ages 0-3 only; a gate may keep one plan for the whole
  horizon and spend the steps it saved elsewhere);
* the mean reward per step in each bin, which shows how fast a kept plan
  loses value on this model and task;
* the longest kept plan (steps acted on one plan).

Writes ``table.md``, ``table.csv`` and ``plan_age.png`` (reward per step and
share of steps against plan age, one curve per method) to ``--out``.
"""
from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path

import matplotlib

from torchrl_aui.experiments import read_metrics
from torchrl_aui.experiments.exp1 import plan_ages
from torchrl_aui.io import read_jsonl
from torchrl_aui.training.checkpoint import buffer_episodes
from torchrl_aui.viz.style import new_figure, save_figure
from torchrl_aui.viz.tables import markdown_table

BINS = (0, 2, 4, 8)
"""Lower edges of the default age bins: 0-1, 2-3, 4-7 and 8 or more steps."""


def acting_ages(replanned: str) -> list[int]:
    """The age of the plan each step acts on: 0 on a replanning step, else the age of the kept plan it judged.

    Examples:
        >>> acting_ages("1001010")
        [0, 1, 2, 0, 1, 0, 1]
    """
    return [0 if flag == "1" else age for flag, age in zip(replanned, plan_ages(replanned))]


def run_records(runs: Path, first: int = 1, last: int | None = None) -> list[dict]:
    """Records as :func:`by_method` reads them, of planner episodes ``first..last`` of every run under ``runs``.

    A run is a folder with ``metrics.csv``, ``decisions.jsonl`` and
    ``checkpoint.pt``: ``runs/<label>/seed<k>`` (label: the method's folder)
    or ``runs/seed<k>`` (label: the folder ``runs``). Episodes past the
    checkpoint's buffer or past ``last`` are left out.
    """
    records = []
    for metrics in sorted(runs.glob("seed*/metrics.csv")) + sorted(runs.glob("*/seed*/metrics.csv")):
        run = metrics.parent
        label = (runs if run.parent == runs else run.parent).name
        marks = {d["iteration"]: d["replanned"] for d in read_jsonl(run / "decisions.jsonl", what="decisions log")}
        for row, transitions in buffer_episodes(run / "checkpoint.pt", read_metrics(metrics)):
            iteration, steps = int(row["iteration"]), int(row["steps"])
            if last is not None and iteration > last:
                break
            if iteration < max(first, 1):
                continue
            if len(marks.get(iteration, "")) != steps:
                raise SystemExit(f"{run}: decisions.jsonl has no {steps} marks for iteration {iteration}")
            step_rewards = transitions["next", "reward"].reshape(-1).tolist()
            records.append({"label": label, "seed": int(run.name.removeprefix("seed")), "reward": sum(step_rewards),
                            "steps": steps, "replans": marks[iteration].count("1"),
                            "replanned": marks[iteration], "rewards": step_rewards})
    return records


def by_method(records: list[dict], bins=BINS) -> list[dict]:
    """One row per label, in log order: share of steps and mean reward per step in each age bin."""
    edges = sorted(bins)
    rows: dict[str, dict] = {}
    for r in records:
        if not r.get("replanned") or not r.get("rewards"):
            continue
        row = rows.setdefault(r["label"], {"seeds": set(), "episodes": [], "steps": 0, "replans": 0,
                                           "by_age": defaultdict(lambda: [0.0, 0])})
        row["seeds"].add(r["seed"])
        row["episodes"].append(r["reward"])
        row["steps"] += r["steps"]
        row["replans"] += r["replans"]
        for age, reward in zip(acting_ages(r["replanned"]), r["rewards"]):
            row["by_age"][age][0] += reward
            row["by_age"][age][1] += 1
    out = []
    for label, row in rows.items():
        sums = dict(sorted(row["by_age"].items()))
        totals, counts = dict.fromkeys(edges, 0.0), dict.fromkeys(edges, 0)
        for age, (total, n) in sums.items():
            b = max(e for e in edges if e <= age)
            totals[b] += total
            counts[b] += n
        steps = sum(counts.values())
        out.append({
            "label": label, "seeds": len(row["seeds"]), "replan_rate": row["replans"] / row["steps"],
            "episode_reward": sum(row["episodes"]) / len(row["episodes"]), "longest": 1 + max(sums),
            **{f"share_{b}": counts[b] / steps for b in edges},
            **{f"reward_{b}": totals[b] / counts[b] if counts[b] else float("nan") for b in edges},
            "by_age": {age: (total / n, n) for age, (total, n) in sums.items()},
        })
    return out


def bin_names(bins=BINS) -> list[str]:
    """``["0-1", "2-3", "4-7", ">= 8"]`` for the default bins."""
    edges = sorted(bins)
    return [f"{lo}-{hi - 1}" if hi - 1 > lo else str(lo) for lo, hi in zip(edges, edges[1:])] + [f">= {edges[-1]}"]


def plot(rows: list[dict], path: Path, min_steps: int) -> Path:
    """Reward per step and share of steps against plan age, ages seen at least ``min_steps`` times."""
    fig = new_figure((11, 4))
    left, right = fig.subplots(1, 2)
    colors = matplotlib.colormaps["tab20"].colors
    for i, row in enumerate(rows):
        ages = [a for a, (_, n) in row["by_age"].items() if n >= min_steps]
        total = sum(n for _, n in row["by_age"].values())
        style = dict(ls="--" if row["label"].startswith(("NSKIP", "Baseline")) else "-", color=colors[i % len(colors)])
        left.plot(ages, [row["by_age"][a][0] for a in ages], marker=".", label=row["label"], **style)
        right.plot(ages, [row["by_age"][a][1] / total for a in ages], marker=".", label=row["label"], **style)
    left.set_xlabel("age of the plan acted on [steps since it was made]")
    left.set_ylabel(f"mean reward per step (ages seen >= {min_steps} times)")
    right.set_xlabel("age of the plan acted on [steps since it was made]")
    right.set_ylabel("share of the method's steps")
    right.set_yscale("log")
    for ax in (left, right):
        ax.grid(alpha=0.3)
    right.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--episodes", help="an Experiment I log (episodes.jsonl)")
    source.add_argument("--runs", help="a folder of online runs (torchrl-aui exp2 --out, or train --out)")
    p.add_argument("--from-episode", type=int, default=1, help="with --runs: the first planner episode read")
    p.add_argument("--to-episode", type=int, default=None, help="with --runs: the last planner episode read")
    p.add_argument("--labels", nargs="+", default=None, help="methods to report, in this order (default: all)")
    p.add_argument("--bins", nargs="+", type=int, default=list(BINS), help="lower edges of the age bins")
    p.add_argument("--min-steps", type=int, default=20, help="ages seen fewer times are left out of the figure")
    p.add_argument("--out", required=True)
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    if 0 not in args.bins:
        raise SystemExit(f"--bins must start at 0, got {args.bins}")
    if args.runs is not None:
        source = args.runs
        records = run_records(Path(args.runs), args.from_episode, args.to_episode)
    else:
        source = args.episodes
        records = read_jsonl(args.episodes, what="Experiment I log")
    rows = by_method(records, args.bins)
    if args.labels:
        found = {r["label"]: r for r in rows}
        missing = [label for label in args.labels if label not in found]
        if missing:
            raise SystemExit(f"no episodes with per-step marks of {missing} in {source}; found {sorted(found)}")
        rows = [found[label] for label in args.labels]
    if not rows:
        raise SystemExit(f"no episode of {source} has per-step replanning marks and rewards")
    edges, names = sorted(args.bins), bin_names(args.bins)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    header = ["method", "seeds", "rate", "episode reward", "longest plan",
              *(f"steps at age {n}" for n in names), *(f"reward per step, age {n}" for n in names)]
    lines = [[r["label"], r["seeds"], f"{r['replan_rate']:.3f}", f"{r['episode_reward']:.1f}", r["longest"],
              *(f"{r[f'share_{b}']:.2f}" for b in edges),
              *("" if math.isnan(r[f"reward_{b}"]) else f"{r[f'reward_{b}']:.3f}" for b in edges)]
             for r in rows]
    (out / "table.md").write_text(markdown_table(header, lines) + "\n")
    with open(out / "table.csv", "w", newline="") as f:
        fields = [k for k in rows[0] if k != "by_age"]
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: r[k] for k in fields} for r in rows)
    plot(rows, out / "plan_age.png", args.min_steps)
    print((out / "table.md").read_text(), end="")
    return rows


if __name__ == "__main__":
    main()
