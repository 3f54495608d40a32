"""Experiment II: online training from scratch while the gates skip replanning.

Trains one run per (method, seed), each exactly like ``examples/train.py``
with the method's gate, in parallel processes:

    python examples/exp2.py --task pets_cartpole --episodes 15 --seeds 0 1 2 --workers 2 \
        --methods baseline nskip:n=3 nskip:n=4 fut:beta=4,lookahead=1 bicho:beta=8,lookahead=10 \
        --out runs/exp2_cartpole

Runs live in ``<out>/<method label>/seed<k>/``; every run checkpoints after
each episode, so rerunning the command resumes unfinished runs and skips
finished ones. Then ``examples/exp2_report.py --runs <out>`` writes the table
and the figures.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl_aui.gates import gate_label, make_gate
from torchrl_aui.tasks import get_task
from torchrl_aui.training import train

DEFAULT_METHODS = ["baseline", "nskip:n=3", "nskip:n=4", "fut:beta=4,lookahead=1", "bicho:beta=8,lookahead=10"]


def run_one(job: dict) -> dict:
    torch.set_num_threads(1)
    res = train(job["task"], job["preset"], episodes=job["episodes"], seed=job["seed"], out_dir=job["out_dir"],
                resume=True, gate=job["gate"], progress=False, logger="csv")
    planned = res.rows[1:]
    return {**job, "best": max(r["episode_reward"] for r in planned),
            "replan_rate": sum(r["replans"] for r in planned) / sum(r["steps"] for r in planned),
            "wall": sum(r["iteration_time"] for r in res.rows)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pets_cartpole")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--episodes", type=int, default=15)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", default=DEFAULT_METHODS, help="gate specs; 'baseline' is PETS")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="runs/exp2")
    args = p.parse_args(argv)
    get_task(args.task)
    for spec in args.methods:
        make_gate(spec)  # unknown names fail here, listing the known ones
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps(
        {"task": args.task, "preset": args.preset, "episodes": args.episodes, "seeds": args.seeds,
         "methods": {gate_label(s): s for s in args.methods}}, indent=2))
    # the slowest runs first, so that parallel workers finish together
    jobs = [{"task": args.task, "preset": args.preset, "episodes": args.episodes, "seed": seed, "gate": spec,
             "label": gate_label(spec), "out_dir": str(out / gate_label(spec) / f"seed{seed}")}
            for spec in args.methods for seed in args.seeds]
    with tqdm(total=len(jobs), desc=f"exp2 runs ({args.task})") as bar:
        if args.workers > 1:
            pool = mp.get_context("spawn").Pool(args.workers)
            results = pool.imap_unordered(run_one, jobs)
        else:
            pool, results = None, map(run_one, jobs)
        for r in results:
            bar.set_postfix_str(f"{r['label']} seed {r['seed']}: best {r['best']:.1f}, "
                                f"replan {r['replan_rate']:.0%}, {r['wall']:.0f} s")
            bar.update()
        if pool is not None:
            pool.close()
            pool.join()
    print(f"done; report with: python examples/exp2_report.py --runs {out}")


if __name__ == "__main__":
    main()
