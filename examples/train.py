"""Train PETS on a registered task, one episode per iteration, optionally with a replanning gate.

    python examples/train.py --task pets_cartpole --preset cpu --episodes 15 --seed 0
    python examples/train.py --gate bicho:beta=8,lookahead=10 --out runs/bicho_seed0

Writes ``runs/<task>/seed<seed>/`` (metrics.csv, TorchRL logger files,
checkpoint.pt, reward.png); ``--resume`` continues an interrupted run.
"""
import argparse

import torch

from torchrl_aui.plotting import plot_rewards
from torchrl_aui.tasks import get_task, list_tasks
from torchrl_aui.training import train


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pets_cartpole", help=f"one of {list_tasks()}")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--episodes", type=int, default=None, help="planner episodes after the random one")
    p.add_argument("--gate", default="baseline", help="gate spec, e.g. nskip:n=3, fut:beta=4,lookahead=1 "
                   "(default baseline = replan every step)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/<task>/seed<seed>)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--logger", default="csv", help="csv, tensorboard, wandb, mlflow or none")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    get_task(args.task)
    result = train(
        args.task, args.preset, episodes=args.episodes, seed=args.seed, out_dir=args.out,
        resume=args.resume, logger=args.logger, device=args.device, gate=args.gate,
    )
    plot_rewards({f"seed {args.seed}": result.rows}, result.out_dir / "reward.png",
                 title=f"{args.gate} on {args.task} ({args.preset} preset)")
    best = max(result.rewards[1:], default=float("nan"))
    wall = result.rows[-1]["wall_time"] if result.rows else 0.0
    print(f"best planner episode reward {best:.1f}, wall time {wall:.0f} s, run dir {result.out_dir}")


if __name__ == "__main__":
    main()
