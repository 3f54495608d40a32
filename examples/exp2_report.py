"""Table and figure of Experiment II from the runs written by examples/exp2.py.

    python examples/exp2_report.py --runs runs/exp2_cartpole --out docs/results/exp2_cartpole

Writes table.md, table.csv and exp2.png (reward against relative wall time,
replanning rate and prediction error by episode); on pets_cartpole the
paper's numbers stand beside ours. Refuses to report over an incomplete set of
runs: it names the missing or unfinished (gate, seed) runs instead of
averaging what is there.

Library: torchrl_aui.experiments.exp2_report.
"""
from __future__ import annotations

import argparse
import sys

from torchrl_aui.analysis import MissingRunsError
from torchrl_aui.cli import report_arguments
from torchrl_aui.experiments import exp2_report


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = report_arguments(parser).parse_args(argv)
    try:
        report = exp2_report(args.runs, args.out, baseline=args.baseline, keep_runs=args.keep_runs)
    except MissingRunsError as err:
        sys.exit(f"exp2_report: {err}")
    print(report.markdown, end="")


if __name__ == "__main__":
    main()
