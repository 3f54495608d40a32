"""Is an online loss in the gate's decisions or in the model it trained? Every trained model under every controller.

    for k in 0 1 2 3 4; do
      torchrl-aui exp1 --checkpoint runs/budget_cartpole/NSKIP4/seed$k/checkpoint.pt --seeds 0 1 2 \\
        --gates baseline nskip:n=4 "spread:max_age=10,budget=0.2" "fsa:max_age=10,budget=0.2" \\
        --out runs/decompose_cartpole/NSKIP4_seed$k
    done   # likewise for the capped Spread and FSA runs' checkpoints
    python benchmarks/budget_decompose.py --runs runs/decompose_cartpole --reference NSKIP4 \\
        --out docs/results/budget_online/cartpole_decompose

Each folder ``<model>_seed<k>`` of ``--runs`` holds Experiment I episodes of
the model that the online run ``<model>`` of seed ``k`` trained (its last
checkpoint), under several controllers, on the same test seeds; a folder
``<model>_ep<N>_seed<k>`` holds those of the run's model after ``N``
planner episodes (a kept ``checkpoint_ep<N>.pt``), paired with the other
models of the same ``N``. Two paired
differences separate the two causes of an online gap between a gate and
N-Skip at the same rate:

* the *model* effect: one controller, the gate's model against the
  reference's (``--reference``), paired by training seed and test seed;
* the *decision* effect: one model, a controller against N-Skip's, paired
  likewise.

Writes ``table.md`` and ``table.csv`` (mean reward and replanning rate of
every model and controller, then the paired differences with Student's t
95 % intervals over the pairs).
"""
from __future__ import annotations

import argparse
import csv
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_aui.analysis import mean_interval
from torchrl_aui.io import read_jsonl
from torchrl_aui.viz.tables import markdown_table

FOLDER = re.compile(r"^(?P<model>.+?)(?:_ep(?P<stage>\d+))?_seed(?P<seed>\d+)$")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", required=True, help="folder of <model>_seed<k> Experiment I folders")
    parser.add_argument("--reference", default="NSKIP4", help="the model whose run is the reference")
    parser.add_argument("--controller", default="NSKIP4", help="the controller decisions are compared against")
    parser.add_argument("--out", default=None, help="where table.md and table.csv go (default: print only)")
    return parser


def load(root: Path) -> dict:
    """``{(model, controller): {(train seed, stage, test seed): (reward, rate, replanned)}}``.

    The stage is ``None`` for a last model; ``replanned`` is the episode's per-step marks (``None`` if not
    recorded).
    """
    out: dict = defaultdict(dict)
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        match = FOLDER.match(folder.name)
        path = folder / "episodes.jsonl"
        if match is None or not path.exists():
            continue
        for e in read_jsonl(path):
            key = (int(match["seed"]), None if match["stage"] is None else int(match["stage"]), int(e["seed"]))
            out[match["model"], e["label"]][key] = (float(e["reward"]), e["replans"] / e["steps"], e.get("replanned"))
    return dict(out)


def paired(a: dict, b: dict) -> tuple[int, float, float, float]:
    """``(pairs, mean, low, high)`` of ``a - b`` over their common keys (rewards only)."""
    keys = sorted(set(a) & set(b))
    return (len(keys), *mean_interval([a[k][0] - b[k][0] for k in keys]))


def tables(data: dict, reference: str, controller: str) -> tuple[list[dict], list[dict]]:
    models = sorted({m for m, _ in data}, key=lambda m: (m != reference, m))
    controllers = sorted({c for _, c in data}, key=lambda c: (c != "Baseline", c != controller, c))
    means = []
    for m in models:
        row = {"model": m}
        for c in controllers:
            cell = data.get((m, c), {})
            if cell:
                row[c] = f"{np.mean([v[0] for v in cell.values()]):.1f} ({np.mean([v[1] for v in cell.values()]):.3f})"
        means.append(row)
    diffs = []
    for c in controllers:
        for m in models:
            if m != reference and (m, c) in data and (reference, c) in data:
                n, mean, low, high = paired(data[m, c], data[reference, c])
                diffs.append({"effect": "model", "what": f"{m} model − {reference} model", "under": c,
                              "pairs": n, "diff": mean, "ci_low": low, "ci_high": high})
    for m in models:
        for c in controllers:
            if c not in ("Baseline", controller) and (m, c) in data and (m, controller) in data:
                n, mean, low, high = paired(data[m, c], data[m, controller])
                diffs.append({"effect": "decisions", "what": f"{c} − {controller}", "under": f"{m} model",
                              "pairs": n, "diff": mean, "ci_low": low, "ci_high": high})
    return means, diffs


def main(argv=None):
    args = build_parser().parse_args(argv)
    data = load(Path(args.runs))
    if not data:
        raise SystemExit(f"{args.runs}: no <model>_seed<k> folders with episodes.jsonl")
    means, diffs = tables(data, args.reference, args.controller)
    columns = list(dict.fromkeys(k for row in means for k in row))
    text = ("Mean reward (mean replanning rate) of each model under each controller:\n\n"
            + markdown_table(columns, [[row.get(c, "") for c in columns] for row in means])
            + "\n\nPaired differences, Student's t 95 % intervals over (training seed, test seed) pairs:\n\n"
            + markdown_table(["effect", "difference", "under", "pairs", "mean [95 % CI]"],
                             [[d["effect"], d["what"], d["under"], d["pairs"],
                               f"{d['diff']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}]"] for d in diffs]))
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(text + "\n")
        with open(out / "table.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["effect", "what", "under", "pairs", "diff", "ci_low", "ci_high"])
            writer.writeheader()
            writer.writerows(diffs)
    return means, diffs


if __name__ == "__main__":
    main()
