"""Does a fixed Spread threshold transfer across training? A fresh plan's spread, per checkpoint.

    python benchmarks/spread_scale.py --checkpoints runs/reacher_icem10/seed0/checkpoint.pt \\
        runs/exp2_reacher/SPREAD0.213/seed0/checkpoint.pt --taus 0.213 \\
        --set planner=cem population=200 elites=20 iterations=5

Spread (``torchrl_aui.gates.Spread``) keeps a plan while the plan's particle
std at the next step is at most ``tau``. Its score is the model's own
uncertainty, so it shrinks as the model trains. Here ``Spread(0)`` replans
at every step, so each score is that of a plan made one step earlier: the
smallest score Spread can see at that state. For each checkpoint this
prints its training transitions, the median and 10 / 90 % quantiles of that
score over ``--steps`` steps of one episode per seed in ``--seeds``
(env seed 20000 + k), and, per ``--taus`` value, the share of steps whose
fresh plan already fails it (at 100 % Spread replans every step).
``--set`` replaces planner sizes of each checkpoint's preset.
"""
from __future__ import annotations

import argparse

import torch

from torchrl_aui.experiments.options import PLANNER_FIELDS, check_planner, parse_overrides
from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import Spread
from torchrl_aui.gates.spread import UNCERTAINTIES
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--checkpoints``, ``--seeds`` and ``--taus`` lists; ``--set`` as in ``exp1``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", nargs="+", required=True, metavar="PATH")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED", help="episode seeds (default: 0)")
    p.add_argument("--steps", type=int, default=40, help="steps of each episode (default 40)")
    p.add_argument("--taus", type=float, nargs="+", default=[], metavar="TAU",
                   help="thresholds whose share of failed fresh plans is printed")
    p.add_argument("--uncertainty", default="total", choices=UNCERTAINTIES)
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help=f"planner sizes replacing each checkpoint preset's; keys: {', '.join(PLANNER_FIELDS)}")
    return p


def fresh_plan_spread(checkpoint: str, seeds, steps: int, uncertainty: str = "total",
                      planner_cfg=None) -> tuple[int, torch.Tensor]:
    """``(training transitions, scores)``: Spread's score of a one-step-old plan at each step after the first."""
    task, preset, model, buffer = load_pretrained(checkpoint)
    preset = preset.replace(**(planner_cfg or {}))
    policy = GatedPlanner(make_planner(task, model, preset), Spread(0.0, uncertainty=uncertainty))
    scores = []
    for seed in seeds:
        env = policy.prepare_env(make_env(task))
        env.set_seed(20_000 + seed)
        torch.manual_seed(seed)
        rollout = env.rollout(steps, policy=policy)
        scores.append(rollout["gate", "score"].reshape(-1)[1:])
    return buffer.shape[0], torch.cat(scores)


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.steps < 2:
        p.error(f"--steps must be at least 2, got {args.steps}")
    torch.set_num_threads(1)
    try:
        planner_cfg = check_planner(parse_overrides(args.sets, PLANNER_FIELDS))
    except ValueError as err:
        p.error(str(err))
    taus = "".join(f" fresh plan fails τ {t:g} |" for t in args.taus)
    print(f"| checkpoint | transitions | median | 10 % | 90 % |{taus}")
    print("|---|---|---|---|---|" + "---|" * len(args.taus))
    for path in args.checkpoints:
        n, s = fresh_plan_spread(path, args.seeds, args.steps, args.uncertainty, planner_cfg)
        q = torch.quantile(s, torch.tensor([0.5, 0.1, 0.9])).tolist()
        fails = "".join(f" {float((s > t).float().mean()):.0%} |" for t in args.taus)
        print(f"| {path} | {n} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} |{fails}")


if __name__ == "__main__":
    main()
