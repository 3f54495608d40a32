"""Pick a gate's threshold for a target replanning rate, then check it on fresh seeds.

    python examples/calibrate.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt \
        --gates fut:lookahead=1 bicho:lookahead=10 --targets 0.5 0.25 0.1 \
        --out docs/results/calibration_cartpole

For every gate and target it runs :func:`torchrl_aui.experiments.calibrate_threshold`
on ``--episodes`` calibration episodes (the same seeds for every threshold
tried), then runs ``--check-seeds`` new episodes (seeds 1000..) with the chosen
threshold and reports the rate reached there. Each finished (gate, target) is
appended to ``<out>/calibration.jsonl`` (one whole line, flushed); rerunning
skips it, even after a crash in the middle of a line.

A gate whose rate varies between episodes needs more of them: BICHO on
Cartpole met every target with ``--episodes 30 --check-seeds 30`` and missed
50 % with the defaults (docs/results.md).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.experiments import calibrate_threshold
from torchrl_aui.gates import GATES, gate_label, make_gate, parse_gate_spec
from torchrl_aui.io import append_jsonl, read_jsonl
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained

INITIAL = {"fut": 1.0, "bicho": 1.0, "cb": 0.5, "fsa": 0.5, "nskip": 1}


def calibrate_one(checkpoint: str, spec: str, target: float, episodes: int, iterations: int,
                  check_seeds: int) -> dict:
    """Calibrates one gate spec to one target rate, then measures the rate on fresh seeds."""
    torch.set_num_threads(1)
    task, preset, model, _ = load_pretrained(checkpoint)
    planner = make_planner(task, model, preset)
    name, params = parse_gate_spec(spec)
    thr_name = GATES[name].threshold_name

    def factory(value):
        return make_gate((name, {**params, thr_name: value}))

    def report(threshold, rate):
        print(f"{spec} target {target:.2f}: {thr_name} {threshold:.4g} -> rate {rate:.3f} "
              f"on {episodes} episodes", flush=True)

    res = calibrate_threshold(make_env(task), planner, factory, target, initial=INITIAL[name],
                              steps=preset.task_horizon, episodes=episodes, iterations=iterations,
                              tol=0.02, seed=0, on_run=report)
    policy = GatedPlanner(planner, factory(res.threshold))
    rates, rewards = [], []
    for seed in range(check_seeds):
        env = policy.prepare_env(make_env(task))
        env.set_seed(1000 + seed)
        torch.manual_seed(1000 + seed)
        policy.reset_counters()
        td = env.rollout(preset.task_horizon, policy=policy)
        rates.append(policy.replan_rate)
        rewards.append(float(td["next", "reward"].sum()))
    check = sum(rates) / len(rates)
    return {"spec": spec, "gate": gate_label((name, {**params, thr_name: round(res.threshold, 4)})),
            "target": target, "threshold": res.threshold, "calibration_rate": res.rate,
            "calibration_episodes": episodes, "check_rate": check, "check_rates": rates,
            "check_rewards": rewards, "within_5pp": abs(check - target) <= 0.05, "history": res.history}


def _star(args):
    return calibrate_one(*args)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--gates", nargs="+", default=["fut:lookahead=1", "bicho:lookahead=10"],
                   help="gate specs without their threshold")
    p.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.25, 0.1])
    p.add_argument("--episodes", type=int, default=6, help="calibration episodes per iteration")
    p.add_argument("--iterations", type=int, default=8)
    p.add_argument("--check-seeds", type=int, default=10)
    p.add_argument("--workers", type=int, default=1, help="(gate, target) pairs calibrated in parallel")
    p.add_argument("--out", default="runs/calibration")
    args = p.parse_args(argv)
    for spec in args.gates:  # fail early on a bad spec
        name, params = parse_gate_spec(spec)
        make_gate((name, {**params, GATES[name].threshold_name: INITIAL[name]}))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "calibration.jsonl"
    results = read_jsonl(log, what="calibration log")
    done = {(r["spec"], r["target"]) for r in results}
    todo = [(args.checkpoint, spec, target, args.episodes, args.iterations, args.check_seeds)
            for spec in args.gates for target in args.targets if (spec, target) not in done]
    pool = mp.get_context("spawn").Pool(args.workers) if args.workers > 1 else None
    rows = pool.imap_unordered(_star, todo) if pool else map(_star, todo)
    for row in tqdm(rows, total=len(todo), desc="calibration"):
        results.append(row)
        append_jsonl(log, row)
        tqdm.write(f"{row['gate']:>20}  target {row['target']:.2f}  calibration {row['calibration_rate']:.3f}  "
                   f"check {row['check_rate']:.3f} ({'ok' if row['within_5pp'] else 'MISS'})  "
                   f"reward {sum(row['check_rewards']) / len(row['check_rewards']):.1f}")
    if pool:
        pool.close()
        pool.join()
    results.sort(key=lambda r: (r["spec"], -r["target"]))
    (out / "calibration.json").write_text(json.dumps(results, indent=2))
    lines = ["| gate | target | threshold | episodes (calibration / check) | rate (calibration) | "
             "rate (check seeds) | s.e. | per-episode range | within ±5 pp | check reward |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        rates = torch.tensor(r["check_rates"], dtype=torch.float64)
        se = float(rates.std() / len(rates) ** 0.5) if len(rates) > 1 else float("nan")
        lines.append(f"| {r['gate']} | {r['target']:.2f} | {r['threshold']:.4g} | "
                     f"{r['calibration_episodes']} / {len(rates)} | {r['calibration_rate']:.3f} | "
                     f"{r['check_rate']:.3f} | {se:.3f} | {rates.min():.2f}-{rates.max():.2f} | "
                     f"{'yes' if r['within_5pp'] else 'no'} | "
                     f"{sum(r['check_rewards']) / len(r['check_rewards']):.1f} |")
    (out / "calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
