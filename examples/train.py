"""Train PETS on a registered task, one episode per iteration, optionally with a replanning gate.

    python examples/train.py --task pets_cartpole --preset cpu --episodes 15 --seeds 0
    python examples/train.py --gates bicho:beta=8,lookahead=10 --out runs/bicho
    python examples/train.py --gates nskip:n=3 --video 5   # videos of episodes 5, 10, 15 in <run>/videos

Each (gate, seed) run writes <out>/seed<k>/ (metrics.csv, TorchRL logger
files, checkpoint.pt, reward.png; with several gates <out>/<gate label>/seed<k>/);
--resume continues an interrupted run. The flags are those of
"torchrl-aui train" (torchrl_aui.cli.train_arguments).

Each run is one library call, a TorchRL Collector, ReplayBuffer and Trainer
assembled from the hooks of torchrl_aui.training.hooks:

    from torchrl_aui.training import train
    result = train("pets_cartpole", "cpu", episodes=15, seed=0, gate="nskip:n=3", out_dir="runs/nskip/seed0")
    result.rewards  # one per episode, the random one first

This script is the "torchrl-aui train" command (torchrl_aui.cli), which makes
that call for every gate and seed.
"""
import argparse

from torchrl_aui.cli import run_command, train_arguments


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    run_command("train", train_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    main()
