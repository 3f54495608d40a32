"""The comparison that decides, as the committed tables ran it: ``torchrl-aui compare`` with its searches from 1.

    python benchmarks/gates_vs_nskip.py --checkpoint runs/exp1_model/h200/checkpoint_ep25.pt \\
        --set population=200 elites=20 iterations=5 particles=10 \\
        --gates "fut:lookahead=1" "bicho:lookahead=20,align=plan_start,window=shrinking" fsa \\
        --targets 0.4 0.3 0.2 0.15 0.1 --fixed "bicho:beta=64,lookahead=20" "fut:beta=4,lookahead=1" \\
        --seeds 0 1 2 3 4 5 6 7 8 9 --workers 2 --out runs/gates_vs_nskip_cartpole

The flags are those of ``torchrl-aui compare``
(:func:`torchrl_aui.experiments.compare_gates`, whose docstring has the three
phases), with one default changed: every threshold search starts at
``--initial 1``, where the committed tables' searches started (the command's
default is each gate's own ``initial_threshold``). docs/results.md has the
exact commands of the committed tables.
"""
from __future__ import annotations

import argparse

from torchrl_aui import cli


def build_parser() -> argparse.ArgumentParser:
    """``torchrl-aui compare``'s flags, with ``--initial 1``."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False)
    cli.compare_arguments(p)
    p.set_defaults(initial=1.0, out="runs/gates_vs_nskip")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    try:
        cli.run_command("compare", args)
    except (ValueError, KeyError, TypeError) as err:
        p.exit(2, f"gates_vs_nskip.py: error: {err.args[0] if err.args else err}\n")


if __name__ == "__main__":
    main()
