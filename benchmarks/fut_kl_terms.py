"""How much of FUT's score is plan age? Splits its KL into a variance and a mean term.

    python benchmarks/fut_kl_terms.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt --seeds 0 1 2 \\
        --set population=200 elites=20 iterations=5 particles=10

For diagonal Gaussians ``KL(p' || p*)`` per dimension is
``0.5 (log(var*/var') + var'/var* - 1)`` (the variance term: how much wider
the plan's prediction is than the re-projection) plus
``0.5 (mu' - mu*)^2 / var*`` (the mean term: how far the re-projection moved).
A FUT gate with a threshold it never reaches keeps every plan until it is
used up, so every plan step (age) 1..H-1 is judged; this prints the mean of
both terms at each age (and their median: a few large deviations dominate the
mean), summed over state dimensions (look-ahead 1). One episode per seed ``k``
of the ``--seeds`` list, under env seed 20000 + k; ``--set`` replaces planner
sizes of the checkpoint's preset.
"""
from __future__ import annotations

import argparse
from collections import defaultdict

import torch

from torchrl_aui.experiments.options import PLANNER_FIELDS, check_planner, parse_overrides
from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import FUT
from torchrl_aui.gates.fut import SCALES
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--seeds`` a list, ``--set`` as in ``torchrl-aui exp1``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED",
                   help="episode seeds, a list (default: 0 1 2)")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help="planner sizes replacing the checkpoint preset's, e.g. population=200 elites=20; "
                        f"keys: {', '.join(PLANNER_FIELDS)}")
    p.add_argument("--scale", default="mixture", choices=SCALES,
                   help="FUT's plan variance: mixture (whose KL grows with age) or model")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        planner_cfg = check_planner(parse_overrides(args.sets, PLANNER_FIELDS))
    except ValueError as err:
        p.error(str(err))
    task, preset, model, _ = load_pretrained(args.checkpoint)
    preset = preset.replace(**planner_cfg)
    gate = FUT(beta=float("inf"), lookahead=1, scale=args.scale)
    terms = defaultdict(list)
    compare = gate.compare

    def recording(td, im, ref):
        out = compare(td, im, ref)
        p_loc, p_var, q_loc, q_var, floor = out
        kl = gate.step_kl(p_loc, p_var, q_loc, q_var, floor)[:, 0]
        var_term = gate.step_kl(p_loc, p_var, p_loc, q_var, floor)[:, 0]  # same means: variances only
        mean_term = kl - var_term
        for age, v, m in zip(ref[:, 0].tolist(), var_term.tolist(), mean_term.tolist()):
            terms[age].append((v, m))
        return out

    gate.compare = recording
    policy = GatedPlanner(make_planner(task, model, preset), gate)
    for seed in args.seeds:
        env = policy.prepare_env(make_env(task))
        env.set_seed(20_000 + seed)
        torch.manual_seed(seed)
        env.rollout(preset.task_horizon, policy=policy)
    print("| plan age | steps | variance term: mean (median) | mean term: mean (median) | KL: mean (median) | "
          "variance share of the mean KL |")
    print("|---|---|---|---|---|---|")
    for age in sorted(terms):
        t = torch.tensor(terms[age])
        v, m = t.mean(0).tolist()
        mv, mm = t.median(0).values.tolist()
        print(f"| {age} | {len(t)} | {v:.2f} ({mv:.2f}) | {m:.2f} ({mm:.2f}) | {v + m:.2f} ({float(t.sum(1).median()):.2f}) | "
              f"{v / (v + m):.0%} |")


if __name__ == "__main__":
    main()
