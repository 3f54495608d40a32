"""Train an Experiment I model (PETS Cartpole by default), keeping a checkpoint of every stage.

    python benchmarks/exp1_model.py --stages 15 25 40 --out runs/exp1_model/h200
    python benchmarks/exp1_model.py --stages 15 25 40 --hidden 500 --out runs/exp1_model/h500

PETS (replanning every step, the ``cpu`` preset) trains from scratch for
``max(stages)`` planner episodes (``train(keep_checkpoints=stages)``, the
same as ``torchrl-aui train --keep-checkpoints ...``): the model after
``stages[k]`` episodes is ``<out>/checkpoint_ep<stages[k]>.pt``. Rerunning
the command resumes the run. ``--hidden`` and ``--holdout`` override the
preset's width and holdout ratio (the PETS code trains on all data).

Prints the learning curve and writes ``<out>/learning.png``; the open-loop
prediction error of every stage is measured by
``benchmarks/open_loop_error.py``.
"""
import argparse
from pathlib import Path

import torch

from torchrl_aui.training import train
from torchrl_aui.viz.curves import plot_rewards


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pets_cartpole")
    p.add_argument("--stages", type=int, nargs="+", default=[15, 25, 40])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", type=int, default=None, help="hidden width (cpu preset: 200)")
    p.add_argument("--holdout", type=float, default=None, help="holdout ratio (cpu preset: 0.1)")
    p.add_argument("--out", default="runs/exp1_model/h200")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    overrides = {}
    if args.hidden is not None:
        overrides["hidden"] = args.hidden
    if args.holdout is not None:
        overrides["holdout_ratio"] = args.holdout
    result = train(args.task, "cpu", episodes=max(args.stages), seed=args.seed, out_dir=out, resume=True,
                   logger=None, keep_checkpoints=args.stages, **overrides)
    for episodes in sorted(args.stages):
        best = max(result.rewards[1:episodes + 1])
        print(f"stage {episodes}: best episode {best:.1f}, wall {result.rows[episodes]['wall_time']:.0f} s "
              f"-> {out / f'checkpoint_ep{episodes}.pt'}", flush=True)
    plot_rewards({f"seed {args.seed}": result.rows}, out / "learning.png",
                 title=f"PETS on {args.task}, cpu planner {overrides or ''}")
    for r in result.rows:
        print(f"{r['iteration']:3d} {r['episode_reward']:7.1f} holdout_mse {r['holdout_mse']:.2e}")


if __name__ == "__main__":
    main()
