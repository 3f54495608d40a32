"""Pick a gate's threshold for a target replanning rate, then check it on fresh episodes.

    python examples/calibrate.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt \
        --gates fut:lookahead=1 bicho:lookahead=10 fsa --targets 0.5 0.25 0.1 \
        --out docs/results/calibration_cartpole --workers 2

For every gate spec (without its threshold) and target rate it searches the
threshold on --episodes calibration episodes (seed 0, the same for every
threshold tried; at most --iterations tries), then runs --check-episodes new
episodes (seeds 1000, 1001, ...) with the chosen threshold and reports the
rate reached there. --set changes the planner's sizes (plan_horizon,
population, elites, iterations, alpha, particles), e.g. --set population=200.
Each finished (gate, target) is appended to <out>/calibration.jsonl; rerunning
skips it, also in a log written by the older version of this script.
<out>/calibration.json and calibration.md hold every calibration of <out>.

A gate whose rate varies between episodes needs more of them: BICHO on
Cartpole met every target with --episodes 30 --check-episodes 30 and missed
50 % with the defaults (docs/results.md).

Library: torchrl_aui.experiments.calibrate_gates.
"""
from __future__ import annotations

import argparse

from torchrl_aui.experiments import PLANNER_FIELDS, SweepRunner, calibrate_gates, parse_overrides


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a checkpoint of examples/train.py")
    p.add_argument("--gates", nargs="+", default=["fut:lookahead=1", "bicho:lookahead=10"],
                   help="gate specs without their threshold (default: %(default)s)")
    p.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.25, 0.1], help="replanning rates")
    p.add_argument("--episodes", type=int, default=6, help="calibration episodes per threshold tried (default 6)")
    p.add_argument("--iterations", type=int, default=8, help="thresholds tried at most (default 8)")
    p.add_argument("--check-episodes", type=int, default=10, metavar="N",
                   help="episodes of the chosen threshold, seeds 1000..1000+N-1 (default 10)")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help=f"planner sizes: {', '.join(PLANNER_FIELDS)}")
    p.add_argument("--out", default="runs/calibration")
    SweepRunner.add_arguments(p)
    args = p.parse_args(argv)
    table = calibrate_gates(args.checkpoint, args.gates, args.targets, out=args.out, episodes=args.episodes,
                            iterations=args.iterations, check_episodes=args.check_episodes,
                            planner=parse_overrides(args.set, PLANNER_FIELDS), runner=SweepRunner.from_args(args))
    print(table.markdown(), end="")


if __name__ == "__main__":
    main()
