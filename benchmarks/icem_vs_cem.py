"""iCEM against CEM at the size of "the comparison that decides": reward on paired seeds and model FLOPs per plan.

    python benchmarks/icem_vs_cem.py --checkpoint runs/pets_cartpole/seed0/checkpoint.pt \\
        --seeds 0 1 2 3 4 5 6 7 8 9 --workers 2 --out runs/icem_vs_cem

Every setting below runs the same Experiment I episodes (gate ``baseline``:
replan every step; env seed 10000 + seed, :func:`torchrl_aui.experiments.run_exp1`,
one folder per setting under ``--out``, resumable) on the checkpoint's model.
``--set`` changes every setting alike (e.g. ``plan_horizon=20``).

Settings, fixed before any reward was seen (particles 10 and the preset's
horizon in all; FLOPs per plan on the 3x200 Cartpole model, whose
:attr:`~torchrl_aui.models.ProbabilisticEnsemble.flops_per_row` is 165,600):

* ``cem``: CEM, population 200, elites 20, 5 iterations (1000 candidates per
  plan; 250,250 ensemble rows, 4.14e10 FLOPs);
* ``icem_100x3``: iCEM, population 100 decaying by 1.25 (100, 80, 64),
  elites 10 of which 3 kept, 3 iterations, colored noise beta 2, the mean
  in the last iteration, execute the mean (254 candidates per plan after the
  first: 0.255 of CEM's FLOPs), the ``icem_large`` preset;
* ``icem_100x4``: the same with 4 iterations (100, 80, 64, 51: 308
  candidates, 0.309 of CEM's FLOPs).

The goal (issue #14): iCEM >= 98 % of CEM's reward at <= 1/3 of its model
FLOPs per plan. The report gives, per setting, the reward mean and std over
seeds, FLOPs per plan (``plan_flops / replans`` of the records) and per
episode, their ratio to CEM's, and the paired difference to CEM with a
Student's t 95 % interval (:func:`torchrl_aui.analysis.paired_vs_nskip`
with CEM as the reference: both replan at every step, so the reference's
reward is taken at the same seed); written to ``--csv``.
"""
from __future__ import annotations

import argparse
import csv
import statistics
from pathlib import Path

from torchrl_aui.analysis import paired_vs_nskip
from torchrl_aui.experiments import SweepRunner, run_exp1
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides

SIZE = {"particles": 10}
SETTINGS = {
    "cem": {"planner": "cem", "population": 200, "elites": 20, "iterations": 5, **SIZE},
    "icem_100x3": {"planner": "icem", "population": 100, "elites": 10, "iterations": 3, "decay": 1.25,
                   "keep_elites": 0.3, "noise_beta": 2.0, "execute_best": False, **SIZE},
    "icem_100x4": {"planner": "icem", "population": 100, "elites": 10, "iterations": 4, "decay": 1.25,
                   "keep_elites": 0.3, "noise_beta": 2.0, "execute_best": False, **SIZE},
}
REFERENCE = "cem"
COLUMNS = ("setting", "planner", "population", "elites", "iterations", "decay", "seeds", "reward_mean",
           "reward_std", "reward_vs_cem", "diff_mean", "diff_ci_low", "diff_ci_high", "flops_per_plan",
           "flops_per_episode", "flops_ratio_vs_cem", "plan_time_per_episode")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--checkpoint", default="runs/pets_cartpole/seed0/checkpoint.pt",
                   help="a Cartpole checkpoint of torchrl-aui train")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="episode seeds (paired)")
    p.add_argument("--set", dest="sets", nargs="*", default=[], metavar="KEY=VALUE",
                   help=f"planner fields changed in every setting ({', '.join(PLANNER_FIELDS)})")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS),
                   help="which settings to run (the reference 'cem' is always run)")
    p.add_argument("--workers", type=int, default=1, help="episodes run at once")
    p.add_argument("--out", default="runs/icem_vs_cem", help="folder of the Experiment I runs")
    p.add_argument("--csv", default="docs/results/icem_vs_cem.csv", help="the summary table")
    return p


def summarise(label: str, cfg: dict, records: list[dict], reference: list[dict]) -> dict:
    """One row of :data:`COLUMNS` for ``records`` of setting ``label`` against the ``reference`` (CEM) records."""
    rewards = [r["reward"] for r in records]
    per_plan = sum(r["plan_flops"] for r in records) / sum(r["replans"] for r in records)
    ref_per_plan = sum(r["plan_flops"] for r in reference) / sum(r["replans"] for r in reference)
    paired = paired_vs_nskip(records, reference)
    ref_mean = statistics.fmean(r["reward"] for r in reference)
    return {
        "setting": label, "planner": cfg["planner"], "population": cfg["population"], "elites": cfg["elites"],
        "iterations": cfg["iterations"], "decay": cfg.get("decay", ""), "seeds": len(records),
        "reward_mean": statistics.fmean(rewards), "reward_std": statistics.pstdev(rewards),
        "reward_vs_cem": statistics.fmean(rewards) / ref_mean, "diff_mean": paired["diff_mean"],
        "diff_ci_low": paired["diff_ci_low"], "diff_ci_high": paired["diff_ci_high"],
        "flops_per_plan": per_plan, "flops_per_episode": statistics.fmean(r["plan_flops"] for r in records),
        "flops_ratio_vs_cem": per_plan / ref_per_plan,
        "plan_time_per_episode": statistics.fmean(r["plan_time"] for r in records),
    }


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    extra = parse_overrides(args.sets, PLANNER_FIELDS)
    runner = SweepRunner(workers=args.workers)
    labels = [REFERENCE] + [s for s in args.settings if s != REFERENCE]
    results = {}
    for label in labels:
        cfg = {**SETTINGS[label], **extra}
        result = run_exp1(args.checkpoint, ["baseline"], args.seeds, out=Path(args.out) / label, planner=cfg,
                          runner=runner, plots=False)
        results[label] = (cfg, sorted(result.records, key=lambda r: r["seed"]))
    rows = [summarise(label, cfg, recs, results[REFERENCE][1]) for label, (cfg, recs) in results.items()]
    Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
    with open(args.csv, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows({k: f"{v:.6g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)
    for row in rows:
        print(f"{row['setting']:>11}: reward {row['reward_mean']:.2f} ± {row['reward_std']:.2f} "
              f"({row['seeds']} seeds, {row['reward_vs_cem']:.1%} of CEM; paired diff {row['diff_mean']:+.2f} "
              f"[{row['diff_ci_low']:+.2f}, {row['diff_ci_high']:+.2f}]), {row['flops_per_plan']:.3g} FLOPs "
              f"per plan ({row['flops_ratio_vs_cem']:.3f} of CEM), plan time {row['plan_time_per_episode']:.1f} s "
              f"per episode")
    print(f"wrote {args.csv}")
    return rows


if __name__ == "__main__":
    main()
