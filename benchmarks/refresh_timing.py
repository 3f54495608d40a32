"""Plan time per episode of refresh_frontier.py's settings, interleaved in one process, so that they share one load.

    python benchmarks/refresh_timing.py --checkpoint runs/exp1_model/h200_seed1/checkpoint_ep25.pt \\
        --seeds 0 1 2 --out runs/zen3/timing.json

For each seed in turn, one episode of each setting (the jobs of
``refresh_frontier.py``, one torch thread): the settings alternate, so a
change of load during the run falls on all of them alike. Prints each
setting's mean plan time (full plans and refreshes) and planning FLOPs per
episode; ``--out`` keeps the episodes and the provenance as JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import refresh_frontier as rf  # noqa: E402  (a script beside this one)

from torchrl_aui.experiments import run_episode  # noqa: E402
from torchrl_aui.io import provenance  # noqa: E402

SETTINGS = ("nskip5", "nskip9", "refresh every step", "refresh(30, 5 particles) every step",
            "refresh(24, 5 particles) every step")
"""The default settings: N-Skip 5 and 9 against the refreshes around 2 % of PETS-CEM's FLOPs."""


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(rf.SETTINGS), metavar="SETTING")
    p.add_argument("--out", default=None, help="a JSON file for the episodes and the provenance")
    return p


def main(argv=None) -> dict[str, dict]:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    jobs = {(j["setting"], j["seed"]): j for j in rf.jobs(args.checkpoint, args.seeds)}
    episodes = []
    for seed in args.seeds:
        for setting in args.settings:
            r = run_episode(jobs[setting, seed])
            episodes.append({"setting": setting, "seed": seed, "reward": r["reward"], "flops": rf.flops(r),
                             "plan_time": rf.plan_time(r)})
    summary = {}
    for setting in args.settings:
        eps = [e for e in episodes if e["setting"] == setting]
        summary[setting] = {k: sum(e[k] for e in eps) / len(eps) for k in ("plan_time", "flops", "reward")}
        print(f"{setting:40s} plan time {summary[setting]['plan_time']:6.2f} s   FLOPs {summary[setting]['flops']:.3e}")
    if args.out:
        Path(args.out).write_text(json.dumps({"episodes": episodes, "provenance": provenance()}, indent=1) + "\n")
    return summary


if __name__ == "__main__":
    main()
