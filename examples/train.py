"""Train PETS on a registered task, one episode per iteration, optionally with a replanning gate.

    python examples/train.py --task pets_cartpole --preset cpu --episodes 15 --seeds 0
    python examples/train.py --gates bicho:beta=8,lookahead=10 --out runs/bicho
    python examples/train.py --gates nskip:n=3 --video 5   # videos of episodes 5, 10, 15 in <run>/videos

Each (gate, seed) run writes <out>/seed<k>/ (metrics.csv, TorchRL logger
files, checkpoint.pt, reward.png; with several gates <out>/<gate label>/seed<k>/);
--resume continues an interrupted run. The flags are those of
"torchrl-aui train" (torchrl_aui.cli.train_arguments).
"""
import argparse
from pathlib import Path

import torch

from torchrl_aui.cli import PRESET_FIELDS, train_arguments
from torchrl_aui.experiments import parse_overrides
from torchrl_aui.gates import gate_label
from torchrl_aui.plotting import plot_rewards
from torchrl_aui.training import train


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    args = train_arguments(parser).parse_args(argv)
    torch.set_num_threads(args.threads)
    root = Path(args.out or f"runs/{args.task}")
    for spec in args.gates:
        for seed in args.seeds:
            # A TorchRL Collector, ReplayBuffer and Trainer assembled from the hooks of torchrl_aui.training.hooks
            result = train(args.task, args.preset, episodes=args.episodes, seed=seed, gate=spec,
                           out_dir=root / (gate_label(spec) if len(args.gates) > 1 else "") / f"seed{seed}",
                           resume=args.resume, logger=args.logger, device=args.device, video=args.video,
                           **parse_overrides(args.sets, PRESET_FIELDS))
            plot_rewards({f"seed {seed}": result.rows}, result.out_dir / "reward.png",
                         title=f"{spec} on {args.task} ({args.preset} preset)")
            best = max(result.rewards[1:], default=float("nan"))
            wall = result.rows[-1]["wall_time"] if result.rows else 0.0
            print(f"best planner episode reward {best:.1f}, wall time {wall:.0f} s, run dir {result.out_dir}")


if __name__ == "__main__":
    main()
