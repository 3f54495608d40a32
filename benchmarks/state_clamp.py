"""PETS with a trained model, its predicted means clamped to the training states' range or not.

    python benchmarks/state_clamp.py --checkpoint runs/halfcheetah/seed0/checkpoint.pt \\
        --margins none 0 0.1 --seeds 30000 30001 30002 --steps 300 --out docs/results/halfcheetah/state_clamp.csv

For every margin and env seed, one real episode of ``--steps`` steps of PETS
(the ``cpu`` CEM replanning every step) with the checkpoint's model. With a
margin ``m`` every predicted mean is clamped to ``[low - m * span, high + m *
span]``, the per-dimension range of the checkpoint buffer's states (the
model's ``state_margin``); ``none`` is the model as trained. Besides the
reward, it counts the share of the predicted means (of all candidates, in
every plan) that fall more than 10 % of the range outside it: how often a
plan is scored on states the data never held. Env and torch are seeded with
the env seed, so the runs are paired.
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import torch

from torchrl_aui.experiments.diagnostics import pets_episode
from torchrl_aui.factory import make_model
from torchrl_aui.training import load_pretrained

FIELDS = ("margin", "seed", "steps", "reward", "outside", "seconds")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--margins", nargs="+", default=["none", "0"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[30000, 30001, 30002])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--out", default=None, help="CSV to write (default: print only)")
    return parser


def episode(loaded: tuple, margin: float | None, seed: int, steps: int) -> dict:
    """One paired episode; ``loaded`` is :func:`~torchrl_aui.training.load_pretrained`'s result."""
    task, preset, trained, buffer = loaded
    model = make_model(task, preset.replace(state_margin=margin)).eval()
    model.load_state_dict(trained.state_dict(), strict=False)
    states = buffer["next", "observation"]
    model.fit_state_bounds(states)
    low, high = states.min(0).values, states.max(0).values
    span = high - low
    counts = {"outside": 0, "all": 0}

    def counted(obs, action):  # model.predict, counting the means outside the range before they are clamped
        mean, logvar = model.raw(model.features(obs, action))
        loc = model.obs_postproc(obs, mean)
        outside = ((loc < low - 0.1 * span) | (loc > high + 0.1 * span)).any(-1)
        counts["outside"] += int(outside.sum())
        counts["all"] += outside.numel()
        if margin is not None:
            loc = torch.maximum(torch.minimum(loc, model.state_high), model.state_low)
        return loc, logvar.exp()

    model.predict = counted
    start = time.perf_counter()
    td = pets_episode(task, model, "cpu", seed, steps)
    return {"margin": "none" if margin is None else margin, "seed": seed, "steps": steps,
            "reward": float(td["next", "reward"].sum()), "outside": counts["outside"] / max(counts["all"], 1),
            "seconds": time.perf_counter() - start}


def main(argv=None):
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    loaded = load_pretrained(args.checkpoint)
    rows = []
    for text in args.margins:
        margin = None if text == "none" else float(text)
        for seed in args.seeds:
            rows.append(episode(loaded, margin, seed, args.steps))
            print(", ".join(f"{k} {rows[-1][k]:.4g}" if isinstance(rows[-1][k], float) else f"{k} {rows[-1][k]}"
                            for k in FIELDS), flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FIELDS)
            writer.writeheader()
            writer.writerows(rows)
    return rows


if __name__ == "__main__":
    main()
