"""Pick a gate's threshold for a target replanning rate, then check it on fresh seeds.

    python examples/calibrate.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt \
        --gates fut:lookahead=1 bicho:lookahead=10 --targets 0.5 0.25 0.1 \
        --out docs/results/calibration_cartpole

For every gate and target it runs :func:`torchrl_aui.gates.calibrate_threshold`
on calibration episodes (seeds 0..), then runs ``--check-seeds`` new episodes
(seeds 1000..) with the chosen threshold and reports the rate reached there.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import GATES, calibrate_threshold, gate_label, make_gate, parse_gate_spec
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained

INITIAL = {"fut": 1.0, "bicho": 1.0, "cb": 0.5, "fsa": 0.5, "nskip": 1}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--gates", nargs="+", default=["fut:lookahead=1", "bicho:lookahead=10"],
                   help="gate specs without their threshold")
    p.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.25, 0.1])
    p.add_argument("--episodes", type=int, default=2, help="calibration episodes per iteration")
    p.add_argument("--iterations", type=int, default=8)
    p.add_argument("--check-seeds", type=int, default=3)
    p.add_argument("--out", default="runs/calibration")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    task, preset, model, _ = load_pretrained(args.checkpoint)
    planner = make_planner(task, model, preset)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for spec in args.gates:
        name, params = parse_gate_spec(spec)
        thr_name = GATES[name].threshold_name
        for target in args.targets:
            def factory(value, name=name, params=params, thr_name=thr_name):
                return make_gate((name, {**params, thr_name: float(value)}))

            torch.manual_seed(0)
            env = make_env(task, seed=0)
            res = calibrate_threshold(env, planner, factory, target, initial=INITIAL[name],
                                      steps=preset.task_horizon, episodes=args.episodes,
                                      iterations=args.iterations, tol=0.02)
            policy = GatedPlanner(planner, factory(res.threshold))
            rates, rewards = [], []
            for seed in range(args.check_seeds):
                env = policy.prepare_env(make_env(task))
                env.set_seed(1000 + seed)
                torch.manual_seed(1000 + seed)
                policy.reset_counters()
                td = env.rollout(preset.task_horizon, policy=policy)
                rates.append(policy.replan_rate)
                rewards.append(float(td["next", "reward"].sum()))
            check = sum(rates) / len(rates)
            row = {"gate": gate_label((name, {**params, thr_name: round(res.threshold, 4)})), "target": target,
                   "threshold": res.threshold, "calibration_rate": res.rate, "check_rate": check,
                   "check_rates": rates, "check_rewards": rewards, "within_5pp": abs(check - target) <= 0.05,
                   "history": res.history}
            results.append(row)
            print(f"{row['gate']:>20}  target {target:.2f}  calibration {res.rate:.3f}  "
                  f"check {check:.3f} ({'ok' if row['within_5pp'] else 'MISS'})  reward {sum(rewards)/len(rewards):.1f}")
    (out / "calibration.json").write_text(json.dumps(results, indent=2))
    lines = ["| gate | target | threshold | rate (calibration) | rate (check seeds) | within ±5 pp | check reward |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['gate']} | {r['target']:.2f} | {r['threshold']:.4g} | {r['calibration_rate']:.3f} | "
                     f"{r['check_rate']:.3f} | {'yes' if r['within_5pp'] else 'no'} | "
                     f"{sum(r['check_rewards']) / len(r['check_rewards']):.1f} |")
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
