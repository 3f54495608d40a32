"""The torchrl-aui command: train, exp1, exp2, calibrate, compare, report.

Every subcommand spells the shared flags the same way:

  --seeds 0 1 2          always a list of seeds
  --gates SPEC ...       gate specs: baseline nskip:n=3 fsa:c=0.9 fut:beta=4,lookahead=1 ...
  --set KEY=VALUE ...    preset fields (train, exp2) or planner sizes (exp1,
                         calibrate, compare), e.g. --set population=200 particles=10
  --backend local|ray, --workers N, --address ADDR
                         where a sweep's jobs run (exp1, exp2, calibrate, compare)
  --import MODULE ...    modules that register your own tasks or gates

"python -m torchrl_aui" is the same command; "torchrl-aui COMMAND --help"
shows an example of each.
"""
from __future__ import annotations

import argparse
import importlib
import shutil
import sys
from pathlib import Path
from typing import Sequence

import torch

from .experiments.calibration import calibrate_gates
from .experiments.compare import NSKIP, TARGETS, compare_gates
from .experiments.exp1 import BURN_IN, run_exp1
from .experiments.exp2 import DEFAULT_GATES, exp2_report, run_exp2
from .experiments.options import PLANNER_FIELDS, PRESET_FIELDS, parse_overrides, parse_refresh
from .experiments.sweep import SweepRunner
from .gates import gate_label
from .io import FolderLockedError, LoadError
from .tasks import get_task, list_tasks

__all__ = ["main", "build_parser", "COMMANDS", "train_arguments", "exp1_arguments", "exp2_arguments",
           "calibrate_arguments", "compare_arguments", "report_arguments", "run_command"]



def _seeds(p: argparse.ArgumentParser, default: list[int]) -> None:
    p.add_argument("--seeds", type=int, nargs="+", default=default, metavar="SEED",
                   help=f"seeds, a list (default: {' '.join(map(str, default))})")


def _gates(p: argparse.ArgumentParser, default: Sequence[str] | None, what: str, default_text: str = "") -> None:
    shown = default_text or " ".join(default or ())
    p.add_argument("--gates", nargs="+", default=None if default is None else list(default), metavar="SPEC",
                   help=f"{what}, e.g. baseline nskip:n=3 fut:beta=4,lookahead=1 (default: {shown})")


def _imports(p: argparse.ArgumentParser) -> None:
    p.add_argument("--import", nargs="+", action="extend", default=[], dest="imports", metavar="MODULE",
                   help="modules to import first: ones that register your own tasks or gates")


def _sets(p: argparse.ArgumentParser, fields: Sequence[str], what: str) -> None:
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help=f"{what} to replace, e.g. population=200 particles=10; keys: {', '.join(fields)}")


def train_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui train`` (also ``examples/train.py``'s)."""
    p.add_argument("--task", default="pets_cartpole", help=f"a registered task: {', '.join(list_tasks())}")
    p.add_argument("--preset", default="cpu", help="the task's preset (cpu, paper, ...)")
    p.add_argument("--episodes", type=int, default=None, help="planner episodes after the random one "
                   "(default: the preset's online_episodes)")
    _seeds(p, [0])
    _gates(p, ["baseline"], "gate specs, one run per gate and seed")
    _sets(p, PRESET_FIELDS, "preset fields")
    p.add_argument("--out", default=None, help="runs go to <out>/seed<k>, or <out>/<gate label>/seed<k> with "
                   "several gates (default out: runs/<task>)")
    p.add_argument("--resume", action="store_true", help="continue each run from its checkpoint")
    p.add_argument("--logger", default="csv", help="csv, tensorboard, wandb, mlflow or none")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--video", type=int, default=None, metavar="EVERY",
                   help="record every EVERY-th planner episode and the last one as a video, replans marked, in "
                   "<run dir>/videos/iteration<NNN>.mp4 (.gif without the video extra); default: none")
    p.add_argument("--keep-checkpoints", type=int, nargs="+", default=[], metavar="N",
                   help="also keep the checkpoint after planner episode N as <run dir>/checkpoint_ep<N>.pt "
                   "(models of several training stages from one run)")
    p.add_argument("--refresh", nargs="+", default=None, metavar="SPEC [KEY=VALUE]",
                   help="graded replanning: kept steps that gate SPEC would replan are re-optimised by the preset's "
                   "planner with the planner fields KEY=VALUE replaced, e.g. --refresh nskip:n=0 population=16 "
                   "elites=4 iterations=1 keep_elites=0.75 (default: no refresh)")
    _imports(p)
    return p


def exp1_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui exp1`` (also ``examples/exp1.py``'s)."""
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by train")
    _gates(p, None, "gate specs", "the task's sweep, torchrl_aui.experiments.SWEEPS")
    _seeds(p, list(range(10)))
    _sets(p, PLANNER_FIELDS, "planner sizes of the checkpoint's preset")
    p.add_argument("--out", default="runs/exp1", help="folder of episodes.jsonl, the tables and the figures")
    p.add_argument("--video", type=int, nargs="+", default=None, metavar="SEED",
                   help="seeds (among --seeds) whose episodes are recorded as videos, replans marked, in "
                   "<out>/videos/<label>_seed<k>.mp4 (.gif without the video extra); default: none")
    p.add_argument("--device", default="cpu", help="where the episodes run, e.g. cuda (default cpu)")
    p.add_argument("--burn-in", type=int, default=BURN_IN, metavar="EPISODES",
                   help=f"unscored episodes a budgeted gate runs before each scored one (default {BURN_IN})")
    SweepRunner.add_arguments(p)
    return p


def exp2_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui exp2`` (also ``examples/exp2.py``'s)."""
    p.add_argument("--task", default="pets_cartpole", help=f"a registered task: {', '.join(list_tasks())}")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--episodes", type=int, default=15, help="planner episodes per run (default 15)")
    _seeds(p, [0, 1, 2])
    _gates(p, DEFAULT_GATES, "gate specs, one run per gate and seed")
    _sets(p, PRESET_FIELDS, "preset fields")
    p.add_argument("--out", default="runs/exp2", help="runs go to <out>/<gate label>/seed<k>")
    p.add_argument("--device", default="cpu", help="where the runs train and plan, e.g. cuda (default cpu)")
    p.add_argument("--stage", type=int, default=None, metavar="EPISODES",
                   help="advance every run this many planner episodes before any goes on, so that a stopped "
                        "call leaves the runs level (default: each run to --episodes in turn)")
    SweepRunner.add_arguments(p)
    return p


def calibrate_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui calibrate`` (also ``examples/calibrate.py``'s)."""
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by train")
    _gates(p, ["fut:lookahead=1", "bicho:lookahead=10"], "gate specs without their threshold")
    p.add_argument("--targets", type=float, nargs="+", default=[0.5, 0.25, 0.1], metavar="RATE",
                   help="replanning rates to calibrate for (default: 0.5 0.25 0.1)")
    p.add_argument("--episodes", type=int, default=6, help="calibration episodes per threshold tried (default 6)")
    p.add_argument("--iterations", type=int, default=8, help="thresholds tried at most (default 8)")
    p.add_argument("--check-episodes", type=int, default=10, metavar="N",
                   help="fresh episodes of the chosen threshold, seeds 1000..1000+N-1 (default 10)")
    _sets(p, PLANNER_FIELDS, "planner sizes of the checkpoint's preset")
    p.add_argument("--out", default="runs/calibration")
    SweepRunner.add_arguments(p)
    return p


def compare_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui compare`` (also ``benchmarks/gates_vs_nskip.py``'s)."""
    p.add_argument("--checkpoint", required=True, help="a checkpoint written by train")
    p.add_argument("--gates", nargs="*", default=[], metavar="FAMILY",
                   help="gate families, specs without their threshold, calibrated to every --targets rate, "
                        "e.g. spread fut:lookahead=1 fsa")
    p.add_argument("--targets", type=float, nargs="+", default=list(TARGETS), metavar="RATE",
                   help=f"target replanning rates (default: {' '.join(map(str, TARGETS))})")
    p.add_argument("--fixed", nargs="*", default=[], metavar="SPEC",
                   help="full gate specs run as they are, without calibration: the paper's rows "
                        "(fut:beta=4,lookahead=1) or budgets (spread:budget=0.2)")
    p.add_argument("--nskip", type=int, nargs="+", default=list(NSKIP), metavar="N",
                   help=f"the N-Skip curve every row is compared with (default: {' '.join(map(str, NSKIP))})")
    _seeds(p, list(range(10)))
    _sets(p, PLANNER_FIELDS, "planner sizes of the checkpoint's preset")
    p.add_argument("--grid", type=float, nargs="*", default=[], metavar="THRESHOLD",
                   help="instead of a search per target: run every family once at each of these thresholds on "
                        "the calibration episodes and choose each target's by a monotone fit of all of them")
    p.add_argument("--grid-gates", nargs="*", default=[], metavar="FAMILY",
                   help="the --gates families that --grid calibrates (default: all); the others are searched "
                        "per target")
    p.add_argument("--calibration-episodes", type=int, default=4, help="episodes per calibration run (default 4)")
    p.add_argument("--calibration-iterations", type=int, default=5,
                   help="search runs per family and target at most (default 5)")
    p.add_argument("--calibration-seed", type=int, default=0, help="seed of the calibration episodes (default 0)")
    p.add_argument("--tolerance", type=float, default=0.02, help="a search stops within this of the target")
    p.add_argument("--initial", type=float, default=None,
                   help="first threshold of every search (default: the gate's initial_threshold)")
    p.add_argument("--initial-from", default=None, metavar="CSV",
                   help="beta_for_rate.csv of benchmarks/gate_readings.py: its open-loop threshold for a family "
                        "and target, where it has one, is the first one tried")
    p.add_argument("--burn-in", type=int, default=BURN_IN, metavar="EPISODES",
                   help=f"unscored episodes a budgeted gate runs before each scored one (default {BURN_IN})")
    p.add_argument("--phase-split", type=int, default=50,
                   help="the table splits replanning and reward at this step (Cartpole: the swing-up is over by 50)")
    p.add_argument("--out", default="runs/compare", help="folder of the logs, table.csv, table.md and the figure")
    p.add_argument("--csv", default=None, help="also write table.csv to this path")
    SweepRunner.add_arguments(p)
    return p


def report_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags of ``torchrl-aui report`` (also ``examples/exp2_report.py``'s)."""
    p.add_argument("--runs", required=True, help="the --out folder of exp2")
    p.add_argument("--out", default=None, help="default: <runs>/report")
    p.add_argument("--baseline", default="Baseline", help="the label the ratios are taken to (default Baseline)")
    p.add_argument("--keep-runs", action="store_true",
                   help="copy experiment.json and each run's metrics.csv to <out>/runs, from which the report remakes")
    _imports(p)
    return p


def _train(args) -> None:
    from .viz.curves import plot_rewards
    from .training import train

    get_task(args.task)
    overrides = parse_overrides(args.sets, PRESET_FIELDS)
    refresh = parse_refresh(args.refresh)
    root = Path(args.out or f"runs/{args.task}")
    for spec in args.gates:
        for seed in args.seeds:
            run_dir = root / (gate_label(spec) if len(args.gates) > 1 else "") / f"seed{seed}"
            result = train(args.task, args.preset, episodes=args.episodes, seed=seed, out_dir=run_dir,
                           resume=args.resume, logger=args.logger, device=args.device, gate=spec, video=args.video,
                           keep_checkpoints=args.keep_checkpoints, refresh=refresh, **overrides)
            plot_rewards({f"seed {seed}": result.rows}, result.out_dir / "reward.png",
                         title=f"{spec} on {args.task} ({args.preset} preset)")
            best = max(result.rewards[1:], default=float("nan"))
            wall = result.rows[-1]["wall_time"] if result.rows else 0.0
            print(f"{gate_label(spec)} seed {seed}: best planner episode reward {best:.1f}, "
                  f"wall time {wall:.0f} s, run dir {result.out_dir}")


def _exp1(args) -> None:
    result = run_exp1(args.checkpoint, args.gates, args.seeds, out=args.out,
                      planner=parse_overrides(args.sets, PLANNER_FIELDS), runner=SweepRunner.from_args(args),
                      video_seeds=args.video, device=args.device, burn_in=args.burn_in)
    print(next(path for path in result.paths if path.name == "table.md").read_text(), end="")
    for path in result.videos:
        print(f"video: {path}")


def _exp2(args) -> None:
    result = run_exp2(args.task, args.gates, args.seeds, preset=args.preset, episodes=args.episodes, out=args.out,
                      overrides=parse_overrides(args.sets, PRESET_FIELDS), runner=SweepRunner.from_args(args),
                      device=args.device, stage=args.stage)
    print(f"done; report with: torchrl-aui report --runs {result.out}")


def _calibrate(args) -> None:
    table = calibrate_gates(args.checkpoint, args.gates, args.targets, out=args.out, episodes=args.episodes,
                            iterations=args.iterations, check_episodes=args.check_episodes,
                            planner=parse_overrides(args.sets, PLANNER_FIELDS), runner=SweepRunner.from_args(args))
    print(table.markdown(), end="")


def _compare(args) -> None:
    result = compare_gates(args.checkpoint, args.gates, out=args.out, targets=args.targets, fixed=args.fixed,
                           nskip=args.nskip, seeds=args.seeds, planner=parse_overrides(args.sets, PLANNER_FIELDS),
                           grid=args.grid, grid_gates=args.grid_gates, calibration_episodes=args.calibration_episodes,
                           calibration_iterations=args.calibration_iterations, calibration_seed=args.calibration_seed,
                           tolerance=args.tolerance, initial=args.initial, initial_from=args.initial_from,
                           phase_split=args.phase_split, burn_in=args.burn_in, runner=SweepRunner.from_args(args))
    if args.csv:
        shutil.copyfile(result.out / "table.csv", args.csv)
    print(result.markdown(), end="")


def _report(args) -> None:
    print(exp2_report(args.runs, args.out, baseline=args.baseline, keep_runs=args.keep_runs).markdown, end="")


COMMANDS = {
    "train": (train_arguments, _train, "train PETS, or PETS with a gate, online from scratch",
              "torchrl-aui train --task pets_cartpole --preset cpu --episodes 15 --seeds 0 --gates baseline"),
    "exp1": (exp1_arguments, _exp1, "Experiment I: gate sweeps on a pre-trained model, the appendix table",
             "torchrl-aui exp1 --checkpoint runs/pets_cartpole/seed0/checkpoint.pt --seeds 0 1 2 "
             "--gates baseline nskip:n=3 fsa:c=0.9 --set population=200 particles=10 --workers 2"),
    "exp2": (exp2_arguments, _exp2, "Experiment II: online training from scratch with each gate",
             "torchrl-aui exp2 --task pets_cartpole --episodes 15 --seeds 0 1 2 "
             "--gates baseline nskip:n=3 fut:beta=4,lookahead=1 --out runs/exp2_cartpole --workers 2"),
    "calibrate": (calibrate_arguments, _calibrate, "a gate threshold per target replanning rate, checked on "
                  "fresh episodes",
                  "torchrl-aui calibrate --checkpoint runs/pets_cartpole/seed0/checkpoint.pt "
                  "--gates fut:lookahead=1 fsa --targets 0.3 0.15 --out runs/calibration"),
    "compare": (compare_arguments, _compare, "gates at calibrated replanning rates against N-Skip at the same "
                "rate, paired by seed: does a gate beat the schedule?",
                "torchrl-aui compare --checkpoint runs/pets_cartpole/seed0/checkpoint.pt --gates spread "
                "fut:lookahead=1 --targets 0.3 0.2 0.1 --fixed spread:budget=0.2 --seeds 0 1 2 3 4 --workers 2 "
                "--out runs/compare_cartpole"),
    "report": (report_arguments, _report, "the table and figure of Experiment II runs",
               "torchrl-aui report --runs runs/exp2_cartpole --out docs/results/exp2_cartpole"),
}
"""``name: (add_arguments, run, help, example)`` of every subcommand."""


def build_parser() -> argparse.ArgumentParser:
    """The ``torchrl-aui`` parser with one subparser per :data:`COMMANDS` entry.

    Flags must be spelled out (no abbreviations), so that an old ``--seed 3``
    or ``--gate X`` is refused rather than read as ``--seeds`` / ``--gates``.
    """
    parser = argparse.ArgumentParser(prog="torchrl-aui", description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (add_arguments, _, help, example) in COMMANDS.items():
        p = sub.add_parser(name, help=help, description=help, epilog=f"example:\n  {example}", allow_abbrev=False,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_arguments(p)
    return parser


def run_command(name: str, args: argparse.Namespace) -> None:
    """Runs subcommand ``name`` on parsed ``args``, with one torch thread unless ``--threads`` says otherwise."""
    for module in getattr(args, "imports", ()) or ():
        importlib.import_module(module)
    torch.set_num_threads(getattr(args, "threads", 1))
    COMMANDS[name][1](args)


def main(argv: Sequence[str] | None = None) -> None:
    """The ``torchrl-aui`` entry point; a bad argument, a missing or unreadable file or a folder in use exits
    with its message (status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        run_command(args.command, args)
    except (ValueError, KeyError, TypeError, LoadError, FolderLockedError, FileNotFoundError) as err:
        parser.exit(2, f"torchrl-aui {args.command}: error: {err.args[0] if err.args else err}\n")


if __name__ == "__main__":
    sys.exit(main())
