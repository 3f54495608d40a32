"""Experiment I: acting upon imagination with pre-trained dynamics.

Runs one episode per (gate spec, seed) on the model of a checkpoint written
by the online trainer and writes the appendix table (table.csv, table.md) and
the figures to --out, through torchrl_aui.experiments.run_exp1:

    python examples/exp1.py --checkpoint runs/pets_cartpole/seed0/checkpoint.pt \\
        --out runs/exp1_cartpole --seeds 0 1 2 --gates baseline nskip:n=3 fsa:c=0.9 fut:beta=4,lookahead=1 \\
        --set population=200 elites=20 iterations=5 particles=10 --workers 2

Finished episodes are appended to <out>/episodes.jsonl; rerunning the command
runs only the missing ones (an interrupted sweep resumes). --video 0 records
the episodes of seed 0 as videos in <out>/videos, each replan marked.
"""
from __future__ import annotations

import argparse

from torchrl_aui.cli import exp1_arguments
from torchrl_aui.experiments import SweepRunner, run_exp1
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = exp1_arguments(parser).parse_args(argv)
    result = run_exp1(args.checkpoint, args.gates, args.seeds, out=args.out, planner=parse_overrides(args.sets, PLANNER_FIELDS),
                      runner=SweepRunner.from_args(args), video_seeds=args.video, device=args.device,
                      burn_in=args.burn_in)
    print(next(path for path in result.paths if path.name == "table.md").read_text())
    return result


if __name__ == "__main__":
    main()
