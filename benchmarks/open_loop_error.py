"""Open-loop prediction error of trained models against the number of steps predicted ahead.

    python benchmarks/open_loop_error.py --checkpoints runs/exp1_model/h200/checkpoint_ep*.pt \\
        --out docs/results/exp1_model

Collects ``--episodes`` real PETS episodes once (``cpu`` planner, the model of
``--collect-with``, by default the last checkpoint; env seeds 30000 + k; saved
to ``test_episodes.pt`` and reused), then, for every checkpoint and every start step ``t`` of those
episodes, rolls the model out open loop through the actions that were really
executed (TS-inf, ``--particles`` particles) and measures
``||s_{t+k} - mean prediction||`` for ``k = 1 .. H``. This is the error a plan
executed for ``k`` steps without replanning would make if its actions were the
executed ones, measured on the same transitions for every model. Writes
``open_loop_error.csv`` and ``open_loop_error.png``.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

import torch

from torchrl_aui.experiments.diagnostics import collect_pets_episodes, open_loop_error
from torchrl_aui.io import load_file, save_file
from torchrl_aui.training import load_pretrained
from torchrl_aui.viz.style import new_figure, save_figure


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", nargs="+", required=True)
    p.add_argument("--collect-with", default=None, help="checkpoint whose PETS collects the test episodes")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--out", default="runs/open_loop_error")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data_path = out / "test_episodes.pt"
    if data_path.exists():
        data = load_file(data_path, what="test episodes", keys=("observation", "action", "next_observation"))
    else:
        task, preset, model, _ = load_pretrained(args.collect_with or args.checkpoints[-1])
        data = collect_pets_episodes(task, model, preset, args.episodes, log=lambda line: print(line, flush=True))
        save_file(data_path, data)
    rows, curves = [], {}
    for ckpt in args.checkpoints:
        task, preset, model, _ = load_pretrained(ckpt)
        err = open_loop_error(model, task, data, preset.plan_horizon, args.particles)
        name = Path(ckpt).parent.name + "/" + Path(ckpt).stem
        curves[name] = err
        for k in range(err.shape[1]):
            rows.append({"checkpoint": name, "steps_ahead": k + 1, "mean": float(err[:, k].mean()),
                         "median": float(err[:, k].median()), "p90": float(err[:, k].quantile(0.9))})
    with open(out / "open_loop_error.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    fig = new_figure((6.5, 4))
    ax = fig.subplots()
    for name, err in curves.items():
        k = torch.arange(1, err.shape[1] + 1)
        ax.plot(k, err.mean(0), marker=".", label=f"{name} (mean)")
    ax.set_yscale("log")
    ax.set_xlabel("steps predicted open loop")
    ax.set_ylabel("||s - predicted mean||")
    ax.set_title(f"open-loop prediction error on {data['observation'].shape[0]} real PETS episodes")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, out / "open_loop_error.png")
    print("| checkpoint | " + " | ".join(f"k={k}" for k in (1, 3, 5, 10, 15, 20, 25)) + " |")
    print("|---|" + "---|" * 7)
    for name, err in curves.items():
        m = err.mean(0)
        print(f"| {name} | " + " | ".join(f"{m[k - 1]:.3f}" for k in (1, 3, 5, 10, 15, 20, 25) if k <= len(m)) + " |")


if __name__ == "__main__":
    main()
