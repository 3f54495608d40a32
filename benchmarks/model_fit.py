"""Is the model of a training run under-fit, and would another size predict better? Measured on the run's own data.

    python benchmarks/model_fit.py --checkpoint runs/halfcheetah_clamp/seed1/checkpoint_ep10.pt \\
        --data runs/halfcheetah_clamp/seed1/checkpoint.pt --extra-epochs 5 20 50 --fresh 3x200:30 4x200:30 \\
        --out docs/results/halfcheetah/model_fit.csv

``--checkpoint`` is a run's model after ``m`` planner episodes (a
``checkpoint_ep<m>.pt`` of ``train --keep-checkpoints``): the trainer has
fitted it ``preset.epochs`` epochs after each of the episodes ``0..m``,
warm-started. ``--data`` is a later checkpoint of the same run; its buffer
holds episode ``m + 1``, which that model planned but never trained on: the
test episode. Every model below is scored on it:

- ``run``: the run's model as it is;
- ``run+E`` for each ``--extra-epochs E``: the run's model fitted ``E``
  more epochs (a fresh Adam) on the episodes ``0..m`` it was trained on. If
  more epochs score better on the unseen episode, the trainer's
  ``epochs`` leaves the model under-fit;
- ``LxH:E`` for each ``--fresh``: a new ``L``-layer, ``H``-wide ensemble
  (the preset otherwise) fitted ``E`` epochs from scratch on the same data.
  Its weight decays are the preset's when ``L`` is the preset's, else
  PETS' 4x200 ones for 4 layers and their 3-layer cut (the ``cpu``
  presets') for 3.

Each fit holds out ``preset.holdout_ratio`` of the data as the trainer does
and is seeded from ``--seed``. Scores on the test episode: the one-step
NLL and MSE (of the predicted state change, all members), and the open-loop
error (``torchrl_aui.experiments.diagnostics.open_loop_error``: TS-inf
rollouts of ``preset.particles`` particles through the executed actions)
``||s_{t+k} - mean prediction||`` at ``k = 1, 10`` and the plan horizon,
median and 90th percentile over the episode's start steps; the fit's wall
time; the model's FLOPs per row. Rows are appended to ``--out``.
"""
from __future__ import annotations

import argparse
import copy
import re
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_aui.experiments.diagnostics import open_loop_error
from torchrl_aui.factory import make_model
from torchrl_aui.io import append_csv
from torchrl_aui.models.train import evaluate, fit_ensemble
from torchrl_aui.tasks.task import DECAYS_3X200, PETS_DECAYS_4X200
from torchrl_aui.training import load_pretrained
from torchrl_aui.training.checkpoint import buffer_episodes, load_checkpoint

COLUMNS = ("checkpoint", "train_episodes", "test_episode", "model", "layers", "hidden", "epochs", "fit_s",
           "flops_per_row", "train_mse", "test_nll", "test_mse", "ole_k1_median", "ole_k10_median",
           "ole_horizon_median", "ole_horizon_p90", "horizon")


def parse_fresh(spec: str) -> tuple[int, int, int]:
    """``"3x200:30"`` as ``(layers, hidden, epochs)``."""
    match = re.fullmatch(r"(\d+)x(\d+):(\d+)", spec)
    if match is None:
        raise argparse.ArgumentTypeError(f"--fresh takes LAYERSxHIDDEN:EPOCHS (e.g. 3x200:30), got {spec!r}")
    return tuple(int(g) for g in match.groups())


def sized(preset, layers: int, hidden: int):
    """``preset`` with ``layers`` hidden layers of ``hidden`` units and weight decays for that depth."""
    decays = {3: DECAYS_3X200, 4: PETS_DECAYS_4X200, preset.num_layers: preset.weight_decays}
    if layers not in decays:
        raise SystemExit(f"--fresh: no weight decays known for {layers} layers (3, 4 or the preset's "
                         f"{preset.num_layers})")
    return preset.replace(num_layers=layers, hidden=hidden, weight_decays=decays[layers])


def split_episodes(checkpoint: Path, data: Path) -> tuple[int, TensorDict, TensorDict]:
    """``(m, train, test)``: the checkpoint's iteration ``m``, episodes ``0..m`` flat, and episode ``m + 1``.

    Raises:
        SystemExit: ``data`` is not a later checkpoint of the same run (its first ``m + 1`` episode
            rewards differ), or its buffer ends before episode ``m + 1``.
    """
    model_rows = load_checkpoint(checkpoint)["rows"]
    m = len(model_rows) - 1
    data_rows = load_checkpoint(data)["rows"]
    if [r["episode_reward"] for r in data_rows[:m + 1]] != [r["episode_reward"] for r in model_rows]:
        raise SystemExit(f"{data} is not a checkpoint of the run of {checkpoint}: their episode rewards differ")
    episodes = [steps for _, steps in buffer_episodes(data, data_rows)]
    if len(episodes) < m + 2:
        raise SystemExit(f"{data} holds {len(episodes)} episodes; episode {m + 1} (the test one) is not there yet")
    train = torch.cat([episodes[i] for i in range(m + 1)])
    return m, train, episodes[m + 1]


def score(model, task, train, test, horizon: int, particles: int, seed: int) -> dict[str, float]:
    """One-step and open-loop scores of ``model`` on the ``test`` episode."""
    one = evaluate(model, test)
    data = {"observation": test["observation"][None], "action": test["action"][None],
            "next_observation": test["next", "observation"][None]}
    with torch.no_grad():
        err = open_loop_error(model, task, data, horizon, particles, seed=seed)
    return {"train_mse": evaluate(model, train)["mse"], "test_nll": one["nll"], "test_mse": one["mse"],
            "ole_k1_median": float(err[:, 0].median()), "ole_k10_median": float(err[:, min(10, horizon) - 1].median()),
            "ole_horizon_median": float(err[:, -1].median()), "ole_horizon_p90": float(err[:, -1].quantile(0.9)),
            "horizon": horizon}


def fit(model, train, preset, epochs: int, seed: int) -> float:
    """Fits ``model`` ``epochs`` epochs on ``train`` as the trainer's fit does; returns the wall seconds."""
    torch.manual_seed(seed)
    start = time.perf_counter()
    fit_ensemble(model, train, epochs=epochs, batch_size=preset.batch_size, lr=preset.lr,
                 holdout_ratio=preset.holdout_ratio, generator=torch.Generator().manual_seed(seed))
    return time.perf_counter() - start


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="the run's model after m planner episodes")
    p.add_argument("--data", required=True, help="a later checkpoint of the run, whose buffer holds episode m+1")
    p.add_argument("--extra-epochs", type=int, nargs="*", default=[5, 20, 50])
    p.add_argument("--fresh", type=parse_fresh, nargs="*", default=[], metavar="LxH:E")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/model_fit.csv")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    task, preset, run_model, _ = load_pretrained(args.checkpoint)
    m, train, test = split_episodes(Path(args.checkpoint), Path(args.data))
    candidates = [("run", run_model, 0, None)]
    candidates += [(f"run+{e}", copy.deepcopy(run_model).train(), e, None) for e in args.extra_epochs]
    for layers, hidden, epochs in args.fresh:
        model = make_model(task, sized(preset, layers, hidden))
        candidates.append((f"{layers}x{hidden}:{epochs}", model, epochs, (layers, hidden)))
    rows = []
    for name, model, epochs, size in candidates:
        seconds = fit(model, train, preset, epochs, args.seed) if epochs else 0.0
        model.eval()
        layers, hidden = size or (preset.num_layers, preset.hidden)
        row = {"checkpoint": args.checkpoint, "train_episodes": m + 1, "test_episode": m + 1, "model": name,
               "layers": layers, "hidden": hidden, "epochs": epochs, "fit_s": round(seconds, 2),
               "flops_per_row": model.flops_per_row,
               **score(model, task, train, test, preset.plan_horizon, preset.particles, args.seed)}
        rows.append(row)
        print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                        if k != "checkpoint"), flush=True)
    append_csv(args.out, rows, COLUMNS)
    return rows


if __name__ == "__main__":
    main()
