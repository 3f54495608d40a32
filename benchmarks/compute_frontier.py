"""Reward per planning compute: PETS-CEM, iCEM, N-Skip and an adaptive gate on each (issue #14, item 3).

    python benchmarks/compute_frontier.py --checkpoint runs/exp1_model/h200/checkpoint_ep25.pt \\
        --gates baseline nskip:n=3 nskip:n=5 nskip:n=9 fsa:c=0.9647 \\
        --workers 1 --out runs/compute_frontier_exp1 --reuse runs/icem_vs_cem_exp1
    python benchmarks/compute_frontier.py --checkpoint runs/exp2_reacher/Baseline/seed0/checkpoint.pt \\
        --task reacher --gates baseline nskip:n=3 nskip:n=4 nskip:n=9 fut:beta=15.53,lookahead=1 \\
        --workers 1 --out runs/compute_frontier_reacher --figure docs/results/compute_frontier_reacher.png

Every planner runs the same Experiment I episodes under every gate
(:func:`torchrl_aui.experiments.run_exp1`, env seed 10000 + seed, one folder
per planner under ``--out``, resumable; seeds paired across all settings) on
the checkpoint's model. Settings, fixed before any reward was seen:

* planners, taken from ``benchmarks/icem_vs_cem.py``'s
  :data:`SETTINGS` (particles 10 and the preset's horizon in both):
  ``cem`` = its ``cem`` (CEM, population 200, elites 20, 5 iterations: PETS-CEM)
  and ``icem`` = its ``icem_100x3`` (iCEM, population 100 decaying by 1.25,
  elites 10, 3 iterations);
* gates on each: ``baseline`` (replan every step), ``nskip:n=3``,
  ``nskip:n=5`` and ``fsa:c=0.9``. FSA is the adaptive gate: the best one in
  docs/results.md's "comparison that decides" at 20-40 % replanning, where
  ``c=0.9`` replans about a quarter of the steps; chosen before running.
  On the Experiment I model (the first command) FSA runs at ``c=0.9647``,
  the 15 % threshold of that comparison's grid rule (docs/results.md says
  what had been seen when it was chosen).

FLOPs per episode are the planner's plus the gate's (``plan_flops +
gate_flops`` of the records), averaged over seeds; ``flops_ratio_vs_pets_cem``
divides by the ``cem``/``baseline`` row's. ``--reuse DIR`` seeds a planner's
log with the ``baseline`` episodes of ``DIR/<icem_vs_cem setting>/episodes.jsonl``
(the same job keys and planner config) when its own log is missing, so those
episodes are not run twice.

The CSV holds one task's rows per ``--task``: rows of other tasks already in
it are kept, those of this task replaced.

The goal (issue #14): >= 98 % of PETS-CEM's reward at <= 10 % of its planning
FLOPs per episode, with negative rewards (Reacher's costs) read as a cost of at
most 1/0.98 times PETS-CEM's (:func:`torchrl_aui.analysis.relative_reward`).
The report names the highest-reward point within 10 % of the FLOPs and the
cheapest point at >= 98 % of the reward.
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import statistics
import sys
from pathlib import Path

from torchrl_aui.analysis import relative_reward
from torchrl_aui.experiments import SweepRunner, run_exp1
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides
from torchrl_aui.gates import gate_label


def _icem_vs_cem():
    """``benchmarks/icem_vs_cem.py`` as a module (benchmarks/ is not a package)."""
    name = "icem_vs_cem"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("icem_vs_cem.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


_SETTINGS = _icem_vs_cem().SETTINGS
#: planner label -> the icem_vs_cem setting it is (whose baseline episodes ``--reuse`` can take).
SOURCES = {"cem": "cem", "icem": "icem_100x3"}
PLANNERS = {label: dict(_SETTINGS[source]) for label, source in SOURCES.items()}
GATES = ("baseline", "nskip:n=3", "nskip:n=5", "fsa:c=0.9")
TASK = "cartpole"
REFERENCE = ("cem", "baseline")
REWARD_GOAL, FLOPS_GOAL = 0.98, 0.10
COLUMNS = ("task", "planner", "gate", "seeds", "reward_mean", "reward_std", "flops_per_episode",
           "flops_ratio_vs_pets_cem", "replan_rate", "refresh")
"""The CSV's columns; ``refresh`` is the graded-replanning setting (``benchmarks/refresh_frontier.py``), ``none``
for the rows of this script."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--checkpoint", default="runs/pets_cartpole/seed0/checkpoint.pt",
                   help="a checkpoint of torchrl-aui train or of an exp2 run")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="episode seeds (paired)")
    p.add_argument("--gates", nargs="+", default=list(GATES), help="gate specs (baseline is always run)")
    p.add_argument("--set", dest="sets", nargs="*", default=[], metavar="KEY=VALUE",
                   help=f"planner fields changed in every planner ({', '.join(PLANNER_FIELDS)})")
    p.add_argument("--task", default=TASK, help="the CSV's task column")
    p.add_argument("--workers", type=int, default=1, help="episodes run at once")
    p.add_argument("--out", default="runs/compute_frontier", help="folder of the Experiment I runs")
    p.add_argument("--reuse", default=None, help="an --out of icem_vs_cem.py whose baseline episodes to reuse")
    p.add_argument("--csv", default="docs/results/compute_frontier.csv", help="the summary table")
    p.add_argument("--figure", default="docs/results/compute_frontier.png", help="reward against FLOPs")
    return p


def seed_log(log: Path, source: Path) -> int:
    """Writes ``source``'s ``baseline`` records into ``log`` when ``log`` is missing; returns how many."""
    if log.exists() or not source.exists():
        return 0
    lines = [line for line in source.read_text().splitlines()
             if line.strip() and json.loads(line)["spec"] == "baseline"]
    log.parent.mkdir(parents=True, exist_ok=True)
    log.write_text("".join(line + "\n" for line in lines))
    return len(lines)


def summarise(planner: str, gate: str, records: list[dict], reference_flops: float, task: str = TASK) -> dict:
    """One row of :data:`COLUMNS` for one planner and gate; ``reference_flops``: PETS-CEM's per episode."""
    rewards = [r["reward"] for r in records]
    flops = statistics.fmean(r["plan_flops"] + r["gate_flops"] for r in records)
    return {"task": task, "planner": planner, "gate": gate, "seeds": len(records),
            "reward_mean": statistics.fmean(rewards), "reward_std": statistics.pstdev(rewards),
            "flops_per_episode": flops, "flops_ratio_vs_pets_cem": flops / reference_flops,
            "replan_rate": sum(r["replans"] for r in records) / sum(r["steps"] for r in records), "refresh": "none"}


def best_points(rows: list[dict]) -> dict:
    """The highest-reward row within :data:`FLOPS_GOAL` of the FLOPs and the cheapest at :data:`REWARD_GOAL` reward."""
    ref = next(r for r in rows if (r["planner"], r["gate"]) == REFERENCE)
    cheap = [r for r in rows if r["flops_ratio_vs_pets_cem"] <= FLOPS_GOAL]
    good = [r for r in rows if relative_reward(r["reward_mean"], ref["reward_mean"]) >= REWARD_GOAL]
    best_cheap = max(cheap, key=lambda r: r["reward_mean"], default=None)
    cheapest_good = min(good, key=lambda r: r["flops_per_episode"], default=None)
    met = best_cheap is not None and relative_reward(best_cheap["reward_mean"], ref["reward_mean"]) >= REWARD_GOAL
    return {"reference": ref, "best_within_flops": best_cheap, "cheapest_at_reward": cheapest_good, "met": met}


def plot(rows: list[dict], path: str | Path) -> Path:
    """Reward (mean ± std) against FLOPs per episode, log x, one marker per planner, a line at 98 % of PETS-CEM."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ref = next(r for r in rows if (r["planner"], r["gate"]) == REFERENCE)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (planner, rs), marker in zip(_by_planner(rows).items(), "os^Dv"):
        ax.errorbar([r["flops_per_episode"] for r in rs], [r["reward_mean"] for r in rs],
                    yerr=[r["reward_std"] for r in rs], fmt=marker, capsize=3, label=planner)
        for r in rs:  # the label above, or below where the nearest point (in FLOPs) is higher
            near = min((o for o in rs if o is not r), default=r,
                       key=lambda o: abs(math.log(o["flops_per_episode"] / r["flops_per_episode"])))
            below = near["reward_mean"] > r["reward_mean"]
            ax.annotate(gate_label(r["gate"]), (r["flops_per_episode"], r["reward_mean"]), textcoords="offset points",
                        xytext=(5, -12 if below else 5), fontsize=8)
    floor = ref["reward_mean"] * (REWARD_GOAL if ref["reward_mean"] > 0 else 1 / REWARD_GOAL)
    ax.axhline(floor, color="grey", ls="--", lw=1, label="98 % of PETS-CEM")
    ax.axvline(FLOPS_GOAL * ref["flops_per_episode"], color="grey", ls=":", lw=1, label="10 % of its FLOPs")
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1, 2, 5)))
    ax.xaxis.set_major_formatter(matplotlib.ticker.LogFormatterSciNotation(labelOnlyBase=False))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("planning FLOPs per episode (planner + gate)")
    ax.set_ylabel(f"reward ({rows[0]['seeds']} seeds, mean ± std)")
    ax.set_title(f"Compute frontier, {rows[0]['task']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_rows(path: str | Path, rows: list[dict]) -> Path:
    """Writes ``rows`` (one task's) to the CSV at ``path``, keeping the rows of other tasks already there."""
    path = Path(path)
    tasks = {r["task"] for r in rows}
    kept = []
    if path.exists():
        with open(path, newline="") as f:
            kept = [{**r, "refresh": r.get("refresh") or "none"} for r in csv.DictReader(f) if r["task"] not in tasks]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(kept)
        writer.writerows({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)
    return path


def _by_planner(rows):
    out = {}
    for r in rows:
        out.setdefault(r["planner"], []).append(r)
    return out


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    extra = parse_overrides(args.sets, PLANNER_FIELDS)
    gates = ["baseline"] + [g for g in args.gates if g != "baseline"]
    runner = SweepRunner(workers=args.workers)
    records = {}
    for planner, cfg in PLANNERS.items():
        cfg = {**cfg, **extra}
        log = Path(args.out) / planner / "episodes.jsonl"
        if args.reuse and not extra:
            n = seed_log(log, Path(args.reuse) / SOURCES[planner] / "episodes.jsonl")
            if n:
                print(f"{planner}: reusing {n} baseline episodes of {args.reuse}")
        result = run_exp1(args.checkpoint, gates, args.seeds, out=log.parent, planner=cfg, runner=runner,
                          plots=False)
        for gate in gates:
            records[planner, gate] = sorted((r for r in result.records if r["spec"] == gate),
                                            key=lambda r: r["seed"])
    ref_flops = statistics.fmean(r["plan_flops"] + r["gate_flops"] for r in records[REFERENCE])
    rows = [summarise(planner, gate, recs, ref_flops, args.task) for (planner, gate), recs in records.items()]
    write_rows(args.csv, rows)
    plot(rows, args.figure)
    ref = rows[0]
    for row in rows:
        print(f"{row['planner']:>5} {row['gate']:>10}: reward {row['reward_mean']:.2f} ± {row['reward_std']:.2f} "
              f"({relative_reward(row['reward_mean'], ref['reward_mean']):.1%} of PETS-CEM), "
              f"{row['flops_per_episode']:.3g} FLOPs "
              f"({row['flops_ratio_vs_pets_cem']:.3f}), replan rate {row['replan_rate']:.3f}")
    best = best_points(rows)
    for name in ("best_within_flops", "cheapest_at_reward"):
        r = best[name]
        print(f"{name}: " + ("none" if r is None else f"{r['planner']} {r['gate']}: "
                                                       f"{relative_reward(r['reward_mean'], ref['reward_mean']):.1%}"
                                                       " reward at "
                                                       f"{r['flops_ratio_vs_pets_cem']:.3f} of the FLOPs"))
    print(f"goal {'met' if best['met'] else 'missed'}; wrote {args.csv} and {args.figure}")
    return rows


if __name__ == "__main__":
    main()
