"""Every reading of a gate scored on the same plans: score against plan age, and the β each rate needs.

    python benchmarks/gate_readings.py --checkpoint runs/exp1_model/h200/checkpoint_ep25.pt \\
        --set population=200 elites=20 iterations=5 particles=10 --seeds 200 201 202 203 204 \\
        --gates "bicho:lookahead=20" "bicho:lookahead=20,align=plan_start,reduce=mean" \\
        --paper "bicho:lookahead=20=1,8,64" --out docs/results/gate_readings_cartpole

The episodes (one per ``--seeds`` seed, env seed 10000 + seed; default
200..204) are driven by one controlling gate (``--control``, N-Skip(9) by
default: every plan is judged at ages 1..9). At every judged step, every
reading (a ``--gates`` spec without its threshold) scores the same rows, so
all readings see the same plans, states and ages. From the score of each plan
at each age it estimates, for any threshold ``beta``, how long the plan would
have been kept (the first age whose score reaches ``beta``; ages past the
controller's ``n`` count as ``n + 1``) and hence the replanning rate
``plans / steps`` that ``beta`` gives. This is an open-loop estimate: under
the gate itself, plans start from other states. It is cheap (one set of
episodes for all readings) and good enough to compare a reading's β scale with
the paper's; the closed-loop numbers come from ``gates_vs_nskip.py``.

``--paper`` takes ``reading=b1,b2,...``: the rates those thresholds give, to
compare with the paper's table. Writes ``readings.csv`` (median and quartiles
of every reading's score at every age), ``beta_for_rate.csv`` and
``scores_by_age.png``.
"""
from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from torchrl_aui import keys as K
from torchrl_aui.experiments.options import PLANNER_FIELDS, check_planner, parse_overrides
from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import GATES, Probe, ReplanGate, make_gate, parse_gate_spec
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained

TARGETS = (0.4, 0.3, 0.2, 0.15, 0.1)


def plans_from_log(log: list[tuple[int, dict]]) -> list[list[dict]]:
    """Splits the judged rows into plans: consecutive ages 1, 2, ... of one plan."""
    plans, current = [], []
    for age, scores in log:
        if age == 1 and current:
            plans.append(current)
            current = []
        current.append(scores)
    if current:
        plans.append(current)
    return plans


def rate_at(plans: list[list[dict]], reading: str, beta: float, cap: int) -> float:
    """Estimated replanning rate of ``reading`` at threshold ``beta`` (kept iff score < beta)."""
    steps = 0
    for plan in plans:
        kept = next((a for a, s in enumerate(plan, start=1) if not s[reading] < beta), cap)
        steps += kept
    return len(plans) / steps


def beta_for_rate(plans, reading: str, target: float, cap: int) -> float:
    """The smallest threshold whose estimated rate is at most ``target`` (bisection in log beta).

    NaN if no threshold between the smallest and largest score reaches it.
    """
    scores = np.array([s[reading] for p in plans for s in p], dtype=float)
    finite = scores[np.isfinite(scores) & (scores > 0)]
    if not len(finite):
        return math.nan
    lo, hi = float(finite.min()) / 2, float(finite.max()) * 2
    if rate_at(plans, reading, hi, cap) > target or rate_at(plans, reading, lo, cap) < target:
        return math.nan
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if rate_at(plans, reading, mid, cap) > target:
            lo = mid
        else:
            hi = mid
    return hi


def _probe(spec: str) -> ReplanGate:
    name, params = parse_gate_spec(spec)
    return make_gate((name, {**params, GATES[name].threshold_name: float("inf")}))


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--seeds`` a list, ``--gates`` the readings, ``--set`` as in ``torchrl-aui exp1``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help="planner sizes replacing the checkpoint preset's, e.g. population=200 elites=20; "
                        f"keys: {', '.join(PLANNER_FIELDS)}")
    p.add_argument("--control", default="nskip:n=9", help="the gate spec that drives the episodes")
    p.add_argument("--gates", nargs="+", required=True, metavar="SPEC",
                   help="the readings: gate specs without their threshold, e.g. fut:lookahead=1 bicho:lookahead=20")
    p.add_argument("--paper", nargs="*", default=[], help="reading=b1,b2,...: rates at these thresholds")
    p.add_argument("--seeds", type=int, nargs="+", default=[200, 201, 202, 203, 204], metavar="SEED",
                   help="episode seeds, a list (default: 200 201 202 203 204)")
    p.add_argument("--out", default="runs/gate_readings")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        planner_cfg = check_planner(parse_overrides(args.sets, PLANNER_FIELDS))
    except ValueError as err:
        p.error(str(err))
    readings = args.gates
    task, preset, model, _ = load_pretrained(args.checkpoint)
    preset = preset.replace(**planner_cfg)
    control = make_gate(args.control)
    cap = min(getattr(control, "n", preset.plan_horizon - 1), preset.plan_horizon - 1) + 1
    gate = Probe(control, {r: _probe(r) for r in readings})
    policy = GatedPlanner(make_planner(task, model, preset), gate)
    rewards = []
    for seed in args.seeds:
        env = policy.prepare_env(make_env(task))
        env.set_seed(10_000 + seed)
        torch.manual_seed(seed)
        td = env.rollout(preset.task_horizon, policy=policy)
        rewards.append(float(td["next", "reward"].sum()))
        print(f"seed {seed}: reward {rewards[-1]:.1f}, replanned {float(td[K.GATE_REPLAN].float().mean()):.2f}",
              flush=True)
    plans = plans_from_log(gate.log)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    by_age = defaultdict(lambda: defaultdict(list))
    for plan in plans:
        for age, scores in enumerate(plan, start=1):
            for r, s in scores.items():
                by_age[r][age].append(s)
    with open(out / "readings.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["reading", "age", "n", "q25", "median", "q75"])
        for r in readings:
            for age in sorted(by_age[r]):
                v = np.array(by_age[r][age])
                w.writerow([r, age, len(v), *np.quantile(v, [0.25, 0.5, 0.75]).round(6)])
    lines = ["| reading | " + " | ".join(f"β for {t:.0%}" for t in TARGETS) + " |", "|---|" + "---|" * len(TARGETS)]
    with open(out / "beta_for_rate.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["reading", *[f"beta_{t}" for t in TARGETS]])
        for r in readings:
            betas = [beta_for_rate(plans, r, t, cap) for t in TARGETS]
            w.writerow([r, *[f"{b:.4g}" for b in betas]])
            lines.append(f"| {r} | " + " | ".join(f"{b:.3g}" for b in betas) + " |")
    for item in args.paper:
        reading, _, betas = item.rpartition("=")
        rates = ", ".join(f"β {b}: {rate_at(plans, reading, float(b), cap):.3f}" for b in betas.split(","))
        lines.append(f"\nestimated rates of {reading}: {rates}")
    (out / "beta_for_rate.md").write_text("\n".join(lines) + "\n")
    print(f"{len(plans)} plans, controller {args.control}, mean reward {np.mean(rewards):.1f}")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = defaultdict(list)
    for r in readings:
        groups[r.partition(":")[0]].append(r)
    fig, axes = plt.subplots(len(groups), 1, figsize=(9, 2.8 * len(groups)), squeeze=False)
    for ax, (gate_name, group) in zip(axes[:, 0], groups.items()):
        for r in group:
            ages = sorted(by_age[r])
            ax.plot(ages, [float(np.median(by_age[r][a])) for a in ages], marker=".",
                    label=r.partition(":")[2] or "(defaults)")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_title(f"{gate_name}: median score on the same plans ({args.control})", fontsize=9)
        ax.set_ylabel("median score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("plan age [steps executed]")
    fig.tight_layout()
    fig.savefig(out / "scores_by_age.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
