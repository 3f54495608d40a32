"""Local scaling of the sweep runner: the same Experiment I sweep on 1 and on 2 worker processes.

    python benchmarks/sweep_scaling.py --checkpoint runs/pets_cartpole/seed0/checkpoint.pt \
        --gates baseline nskip:n=3 fsa:c=0.9 fut:beta=4,lookahead=1 --seeds 0 1 --workers 1 2

Runs the sweep once per worker count into a fresh folder, checks that every
count gives the same per-episode rewards, and prints the wall time and the
speed-up over the first count (with ``--backend ray`` the workers are Ray
tasks on a local instance). Wall times depend on what else runs on the
machine: compare counts measured in one call.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from torchrl_aui.experiments import SweepRunner, run_exp1
from torchrl_aui.experiments.options import PLANNER_FIELDS, check_planner, parse_overrides


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--gates", nargs="+", default=["baseline", "nskip:n=3", "fsa:c=0.9", "fut:beta=4,lookahead=1"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to compare")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help=f"planner sizes: {', '.join(PLANNER_FIELDS)}")
    p.add_argument("--import", nargs="+", action="extend", default=[], dest="imports", metavar="MODULE",
                   help="modules that register your own tasks or gates, imported on every worker")
    p.add_argument("--json", default=None, help="also write the results to this file")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    planner = check_planner(parse_overrides(args.sets, PLANNER_FIELDS))
    results, rewards = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for workers in args.workers:
            start = time.perf_counter()
            result = run_exp1(args.checkpoint, args.gates, args.seeds, out=Path(tmp) / f"w{workers}",
                              planner=planner, runner=SweepRunner(backend=args.backend, workers=workers, imports=args.imports),
                              plots=False)
            wall = time.perf_counter() - start
            got = [r["reward"] for r in result.records]
            if rewards is not None and got != rewards:
                raise SystemExit(f"{workers} workers gave other rewards than {args.workers[0]}: {got} vs {rewards}")
            rewards = got
            results.append({"backend": args.backend, "workers": workers, "episodes": len(got), "wall_s": wall,
                            "speedup": results[0]["wall_s"] / wall if results else 1.0})
    print("| backend | workers | episodes | wall [s] | speed-up |\n|---|---|---|---|---|")
    for r in results:
        print(f"| {r['backend']} | {r['workers']} | {r['episodes']} | {r['wall_s']:.1f} | {r['speedup']:.2f} |")
    print(f"same per-episode rewards for every worker count: {rewards}")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "rewards": rewards}, indent=2))
    return results


if __name__ == "__main__":
    main()
