"""PETS learning curve on PETS Cartpole with the cpu preset, several seeds.

    python benchmarks/learning_cartpole.py --seeds 0 1 2 --episodes 15

Target (issue #2): episode reward >= 160 within 15 planner episodes for every
seed (PETS full size: 178.8). Writes docs/results/pets_cartpole_learning.{csv,png}.
"""
import argparse
import csv
import time
from pathlib import Path

import torch

from torchrl_aui.viz.curves import plot_rewards
from torchrl_aui.training import METRICS, train


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--seeds`` a list)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--target", type=float, default=160.0)
    p.add_argument("--runs", default="runs/learning_cartpole")
    p.add_argument("--out", default="docs/results")
    p.add_argument("--resume", action="store_true")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        res = train("pets_cartpole", "cpu", episodes=args.episodes, seed=seed,
                    out_dir=f"{args.runs}/seed{seed}", resume=args.resume, logger="csv")
        runs[seed] = res.rows
        print(f"seed {seed}: best {max(res.rewards[1:]):.1f}, {time.perf_counter() - t0:.0f} s this call")
    with open(out / "pets_cartpole_learning.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["seed", *METRICS])
        w.writeheader()
        for seed, rows in runs.items():
            w.writerows({"seed": seed, **r} for r in rows)
    plot_rewards({f"seed {s}": rows for s, rows in runs.items()}, out / "pets_cartpole_learning.png",
                 title="PETS, PETS Cartpole, cpu preset", threshold=args.target)
    print("| seed | best reward | first episode >= target | wall time [s] |")
    print("|---|---|---|---|")
    met = 0
    for seed, rows in runs.items():
        rewards = [r["episode_reward"] for r in rows]
        hit = next((r["iteration"] for r in rows[1:] if r["episode_reward"] >= args.target), None)
        met += hit is not None
        print(f"| {seed} | {max(rewards[1:]):.1f} | {hit if hit is not None else 'never'} | {rows[-1]['wall_time']:.0f} |")
    print(f"seeds reaching {args.target:g} within {args.episodes} episodes: {met}/{len(runs)}")


if __name__ == "__main__":
    main()
