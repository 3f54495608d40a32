"""Plan against reality: re-run Experiment I episodes and draw each one's plans, re-projections, replans and scores.

One figure per (gate spec, seed) in --out, named after both (with --zoom, a
second one showing only those env steps); with several gates, also an
overview per seed (every gate's first state dim and score side by side).
Each episode repeats the Experiment I episode of the same checkpoint, spec,
seed and planner sizes (env seed 10000 + seed), so it earns the same reward:

    python examples/plan_against_reality.py --checkpoint runs/pets_cartpole/seed0/checkpoint.pt \\
        --gates baseline nskip:n=3 fut:beta=4,lookahead=1 bicho:beta=64,lookahead=20 --seeds 0 \\
        --set population=200 elites=20 iterations=5 particles=10 --zoom 0 60 --out docs/results/plan_against_reality

With ``--refresh SPEC KEY=VALUE...`` the kept steps that gate SPEC would
replan are refreshed by the planner with those fields replaced (graded
replanning), each refresh drawn as a new plan; the figure's name then ends
in ``_refresh_<SPEC>``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_aui.experiments import plan_against_reality, pretrained
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides, parse_refresh
from torchrl_aui.experiments.replay import plan_figure_name, score_threshold
from torchrl_aui.gates import gate_label, make_gate
from torchrl_aui.viz.plans import plot_plan_overview


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a checkpoint of torchrl-aui train")
    parser.add_argument("--gates", nargs="+", default=["baseline"], metavar="SPEC", help="gate specs")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED", help="episode seeds")
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                        help=f"planner sizes: {', '.join(PLANNER_FIELDS)}")
    parser.add_argument("--refresh", nargs="+", default=None, metavar="SPEC [KEY=VALUE]",
                        help="graded replanning: the refresh gate's spec, then the refresh planner's fields")
    parser.add_argument("--zoom", type=float, nargs=2, metavar=("FIRST", "LAST"), help="also draw these env steps")
    parser.add_argument("--out", default="plan_against_reality", help="folder of the figures")
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    planner, out = parse_overrides(args.sets, PLANNER_FIELDS), Path(args.out)
    refresh = parse_refresh(args.refresh)
    task, rollouts = pretrained(args.checkpoint).task.name, {}
    for seed in args.seeds:
        for spec in args.gates:
            name = spec if refresh is None else f"{spec}_refresh_{refresh['gate']}"
            td, fig = plan_against_reality(args.checkpoint, spec, seed, planner=planner, refresh=refresh,
                                           out=out / plan_figure_name(name, seed))
            rollouts[spec, seed] = td
            print(f"{spec} seed {seed}: reward {float(td['next', 'reward'].sum()):.1f}, "
                  f"{int(td['gate', 'replan'].sum())} replans in {td.shape[0]} steps")
            if args.zoom:
                fig.axes[0].set_xlim(*args.zoom)
                fig.savefig(out / plan_figure_name(name, seed, args.zoom), dpi=110, bbox_inches="tight")
        if len(args.gates) > 1:
            plot_plan_overview({gate_label(s): rollouts[s, seed] for s in args.gates}, task=task,
                               thresholds={gate_label(s): score_threshold(make_gate(s)) for s in args.gates},
                               path=out / f"overview_seed{seed}.png", title=f"seed {seed}, {task}")
    return rollouts


if __name__ == "__main__":
    main()
