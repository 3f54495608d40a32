"""How much of its reward PETS keeps when one ensemble member's weights are NaN.

    python examples/nan_member.py --checkpoint runs/exp1_model/h200/checkpoint_ep25.pt --seeds 0 1 2

Loads a model trained by the online trainer and, for every seed, runs one
always-replanning episode (PETS: ``NSkip(0)``) with the healthy model and one
with a copy whose member ``--member`` has NaN in all its weights, with the
checkpoint's preset planner and the same env seed (``10000 + seed``, as
``examples/exp1.py``) and planning seed. The planner leaves the NaN member's
particles out of every candidate's mean return, so it plans with the other
members; the script prints both rewards, their ratio and the count of
non-finite particles.
"""
from __future__ import annotations

import argparse
import copy
import warnings

import torch

from torchrl_aui import GatedPlanner
from torchrl_aui.factory import make_planner
from torchrl_aui.gates import NSkip
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained


def poison(model: torch.nn.Module, member: int) -> torch.nn.Module:
    """A copy of the ensemble whose member ``member`` has NaN weights and biases."""
    if not 0 <= member < model.ensemble_size:
        raise ValueError(f"--member must be in [0, {model.ensemble_size - 1}], got {member}")
    bad = copy.deepcopy(model)
    with torch.no_grad():
        for w, b in zip(bad.weights, bad.biases):
            w[member] = float("nan")
            b[member] = float("nan")
    return bad


def episode(task, preset, model, seed: int) -> dict:
    """One PETS episode; its reward and the planner's non-finite counts."""
    planner = make_planner(task, model, preset)
    policy = GatedPlanner(planner, NSkip(0))
    env = policy.prepare_env(make_env(task))
    env.set_seed(10_000 + seed)
    torch.manual_seed(seed)
    td = env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
    return {"reward": float(td["next", "reward"].sum()), "steps": td.numel(),
            "nonfinite_particles": planner.counters["nonfinite_particles"],
            "nonfinite": planner.counters["nonfinite"]}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--member", type=int, default=0, help="the ensemble member to poison")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    task, preset, model, _ = load_pretrained(args.checkpoint)
    bad = poison(model, args.member)
    rows = []
    print(f"{task.name}, preset planner: population {preset.population}, iterations {preset.iterations}, "
          f"particles {preset.particles}, {model.ensemble_size} members, member {args.member} NaN")
    print("| seed | healthy | one NaN member | ratio | non-finite particles | candidates without any |")
    print("|---|---|---|---|---|---|")
    for seed in args.seeds:
        healthy = episode(task, preset, model, seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the planner's one warning, expected here
            poisoned = episode(task, preset, bad, seed)
        ratio = poisoned["reward"] / healthy["reward"] if healthy["reward"] else float("nan")
        rows.append({"seed": seed, "healthy": healthy, "poisoned": poisoned, "ratio": ratio})
        print(f"| {seed} | {healthy['reward']:.1f} | {poisoned['reward']:.1f} | {ratio:.3f} | "
              f"{poisoned['nonfinite_particles']} | {poisoned['nonfinite']} |", flush=True)
    total = sum(r["poisoned"]["reward"] for r in rows) / sum(r["healthy"]["reward"] for r in rows)
    print(f"mean reward: healthy {sum(r['healthy']['reward'] for r in rows) / len(rows):.1f}, one NaN member "
          f"{sum(r['poisoned']['reward'] for r in rows) / len(rows):.1f} ({total:.1%})")
    return rows


if __name__ == "__main__":
    main()
