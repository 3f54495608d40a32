"""Pick a gate's threshold for a target replanning rate, then check it on fresh episodes.

    python examples/calibrate.py --checkpoint runs/pets_cartpole/seed0/checkpoint.pt \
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

from torchrl_aui.cli import calibrate_arguments
from torchrl_aui.experiments import SweepRunner, calibrate_gates
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = calibrate_arguments(parser).parse_args(argv)
    table = calibrate_gates(args.checkpoint, args.gates, args.targets, out=args.out, episodes=args.episodes,
                            iterations=args.iterations, check_episodes=args.check_episodes,
                            planner=parse_overrides(args.sets, PLANNER_FIELDS), runner=SweepRunner.from_args(args))
    print(table.markdown(), end="")


if __name__ == "__main__":
    main()
