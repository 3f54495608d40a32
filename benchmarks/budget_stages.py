"""Where an online gap between a budgeted gate and N-Skip lies, stage by stage: the model, the decisions, or online.

    torchrl-aui train --task pets_cartpole --preset cpu --episodes 15 --gates "fsa:max_age=10,budget=0.2" \\
        --seeds 0 1 2 3 4 --out runs/fsa_gap --keep-checkpoints 8 10 12 14
    torchrl-aui train --task pets_cartpole --preset cpu --episodes 15 --gates nskip:n=4 \\
        --seeds 0 1 2 3 4 --out runs/fsa_gap_nskip --keep-checkpoints 8 10 12 14
    # for every seed k and stage N: Experiment I on runs/fsa_gap/seed<k>/checkpoint_ep<N>.pt with
    # nskip:n=4 and the gate into runs/fsa_gap_offline/FSA_ep<N>_seed<k>, and on the N-Skip run's
    # checkpoint with nskip:n=4 into runs/fsa_gap_offline/NSKIP4_ep<N>_seed<k>
    python benchmarks/budget_stages.py --offline runs/fsa_gap_offline --gate-online runs/fsa_gap \\
        --nskip-online runs/fsa_gap_nskip --gate-model FSA --gate-label "FSA,max_age=10@0.2" \\
        --out docs/results/budget_online/cartpole_stages

The model kept after ``N`` planner episodes (``checkpoint_ep<N>.pt``) is the
one that played online episode ``N``. For each training seed ``k`` and stage
``N`` the online gap splits exactly into three parts (offline values are
means over the Experiment I test seeds):

* *model*: offline N-Skip on the gate run's model − offline N-Skip on the
  N-Skip run's model;
* *decisions*: offline gate − offline N-Skip, both on the gate run's model;
* *online*: what is left, ``[online gate − offline gate] − [online N-Skip −
  offline N-Skip on its own model]``: what playing online does differently
  from Experiment I on the same model (a budget's reference comes from the
  last episode, played with the model before; the start state differs).

Writes ``table.md`` and ``table.csv``: each part per stage and over all
stages, with Student's t 95 % intervals over the (seed, stage) pairs and,
wider, over the seeds' means; beside them the gate's replanning rate before
step ``--split`` online and offline on the same models (where the online
runs' ``decisions.jsonl`` and the episodes' ``replanned`` marks are there).
"""
from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from budget_decompose import load  # benchmarks/budget_decompose.py and budget_online.py: scripts beside this one
from budget_online import read_method
from torchrl_aui.analysis import mean_interval
from torchrl_aui.viz.tables import markdown_table

PARTS = ("online gap", "model", "decisions", "online")
EARLY = ("online early rate", "offline early rate")


def early_rate(marks: str, split: int) -> float:
    """The share of replanned steps before step ``split`` in per-step ``"0"``/``"1"`` marks."""
    return marks[:split].count("1") / split


def online(root: Path, split: int) -> tuple[dict, dict]:
    """``({(seed, episode): reward}, {(seed, episode): rate before step split})`` of one method's online runs."""
    runs = read_method(root)
    rewards = {(seed, int(row["iteration"])): row["episode_reward"]
               for seed, run in runs.items() for row in run["rows"]}
    early = {(seed, it): early_rate(marks, split)
             for seed, run in runs.items() for it, marks in run["replanned"].items()}
    return rewards, early


def offline_means(cell: dict, split: int) -> tuple[dict, dict]:
    """``({(seed, stage): mean reward}, {(seed, stage): mean rate before step split})`` over the test seeds of one
    (model, controller) cell of ``budget_decompose.load`` (rates where the episodes recorded their marks)."""
    rewards: dict = {}
    early: dict = {}
    for (seed, stage, _), (reward, _rate, marks) in cell.items():
        rewards.setdefault((seed, stage), []).append(reward)
        if marks is not None:
            early.setdefault((seed, stage), []).append(early_rate(marks, split))
    return ({key: float(np.mean(v)) for key, v in rewards.items()},
            {key: float(np.mean(v)) for key, v in early.items()})


def parts(data: dict, gate_online: dict, nskip_online: dict, gate_model: str, nskip_model: str, gate_label: str,
          nskip_label: str, gate_early: dict | None = None, split: int = 30) -> list[dict]:
    """One row per (seed, stage) found in every source: the online gap, its three parts and, where known, the gate's
    rate before step ``split`` online (``gate_early``) and offline."""
    gate_gate, offline_early = offline_means(data.get((gate_model, gate_label), {}), split)
    gate_nskip, _ = offline_means(data.get((gate_model, nskip_label), {}), split)
    nskip_nskip, _ = offline_means(data.get((nskip_model, nskip_label), {}), split)
    rows = []
    for key in sorted(set(gate_gate) & set(gate_nskip) & set(nskip_nskip)):
        if key not in gate_online or key not in nskip_online:
            continue
        gap = gate_online[key] - nskip_online[key]
        model = gate_nskip[key] - nskip_nskip[key]
        decisions = gate_gate[key] - gate_nskip[key]
        row = {"seed": key[0], "stage": key[1], "online gap": gap, "model": model, "decisions": decisions,
               "online": gap - model - decisions}
        for side, rates in zip(EARLY, (gate_early or {}, offline_early)):
            if key in rates:
                row[side] = rates[key]
        rows.append(row)
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Each part per stage, then over all stages (pairs and seeds' means), with the mean early rates."""
    out = []
    stages = sorted({r["stage"] for r in rows})
    for stage in [*stages, "all"]:
        chosen = [r for r in rows if stage == "all" or r["stage"] == stage]
        line = {"stage": stage, "pairs": len(chosen)}
        for side in EARLY:
            known = [r[side] for r in chosen if side in r]
            line[side] = float(np.mean(known)) if known else math.nan
        for part in PARTS:
            line[part] = mean_interval([r[part] for r in chosen])
            if stage == "all":
                seeds = sorted({r["seed"] for r in chosen})
                line[part + " (seeds)"] = mean_interval([np.mean([r[part] for r in chosen if r["seed"] == k])
                                                         for k in seeds])
        out.append(line)
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--offline", required=True, help="folder of <model>_ep<N>_seed<k> Experiment I folders")
    p.add_argument("--gate-online", required=True, help="the gate's online runs (seed<k>/metrics.csv)")
    p.add_argument("--nskip-online", required=True, help="N-Skip's online runs")
    p.add_argument("--gate-model", default="FSA", help="the gate run's model name in --offline")
    p.add_argument("--nskip-model", default="NSKIP4", help="the N-Skip run's model name in --offline")
    p.add_argument("--gate-label", required=True, help="the gate's label in the Experiment I episodes")
    p.add_argument("--nskip-label", default="NSKIP4", help="N-Skip's label in the Experiment I episodes")
    p.add_argument("--split", type=int, default=30, help="the early rates count the steps before this one")
    p.add_argument("--out", default=None, help="where table.md and table.csv go (default: print only)")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    gate_online, gate_early = online(Path(args.gate_online), args.split)
    nskip_online, _ = online(Path(args.nskip_online), args.split)
    rows = parts(load(Path(args.offline)), gate_online, nskip_online, args.gate_model, args.nskip_model,
                 args.gate_label, args.nskip_label, gate_early, args.split)
    if not rows:
        raise SystemExit(f"no (seed, stage) with every part: check {args.offline} and the online runs")
    lines = summary(rows)

    def cell(v):
        return f"{v[0]:+.1f} [{v[1]:+.1f}, {v[2]:+.1f}]"

    text = markdown_table(["stage", "pairs", *PARTS, *(f"gate's {side} (steps < {args.split})" for side in EARLY)],
                          [[s["stage"], s["pairs"], *(cell(s[p]) for p in PARTS),
                            *("" if math.isnan(s[side]) else f"{s[side]:.2f}" for side in EARLY)] for s in lines])
    everything = lines[-1]
    text += "\n\nOver the seeds' means (all stages): " + ", ".join(
        f"{p} {cell(everything[p + ' (seeds)'])}" for p in PARTS) + "\n"
    print(text, end="")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(text)
        with open(out / "table.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["seed", "stage", *PARTS, *EARLY])
            writer.writeheader()
            writer.writerows(rows)
    return rows


if __name__ == "__main__":
    main()
