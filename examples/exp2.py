"""Experiment II: online training from scratch while the gates skip replanning.

    python examples/exp2.py --task pets_cartpole --episodes 15 --seeds 0 1 2 --workers 2 \
        --gates baseline nskip:n=3 nskip:n=4 fut:beta=4,lookahead=1 bicho:beta=8,lookahead=10 \
        --out runs/exp2_cartpole

Trains one run per (gate, seed), each exactly like examples/train.py with the
gate ("baseline" is PETS). --set replaces preset fields, e.g. --set epochs=2
population=200. Runs live in <out>/<gate label>/seed<k>/ and checkpoint after
every episode; finished runs are logged to <out>/runs.jsonl. Rerunning the
command skips the finished runs and continues the interrupted ones from their
last episode; with a larger --episodes it extends them (--stage 2: two
episodes of every run at a time, so that a stopped call leaves them level).
Then

    python examples/exp2_report.py --runs runs/exp2_cartpole

writes the table and the figure.

Library: torchrl_aui.experiments.run_exp2.
"""
from __future__ import annotations

import argparse

from torchrl_aui.cli import PRESET_FIELDS, exp2_arguments
from torchrl_aui.experiments import SweepRunner, run_exp2
from torchrl_aui.experiments.options import parse_overrides


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = exp2_arguments(parser).parse_args(argv)
    result = run_exp2(args.task, args.gates, args.seeds, preset=args.preset, episodes=args.episodes, out=args.out,
                      overrides=parse_overrides(args.sets, PRESET_FIELDS), runner=SweepRunner.from_args(args),
                      device=args.device, stage=args.stage)
    print(f"done; report with: python examples/exp2_report.py --runs {result.out}")


if __name__ == "__main__":
    main()
