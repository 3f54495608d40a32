"""The comparison that decides: gates at calibrated replanning rates against N-Skip at the same rate.

    python benchmarks/gates_vs_nskip.py --checkpoint runs/exp1_model/h200/checkpoint_ep25.pt \\
        --set population=200 elites=20 iterations=5 particles=10 \\
        --gates "fut:lookahead=1" "bicho:lookahead=20,align=plan_start,window=shrinking" fsa \\
        --targets 0.4 0.3 0.2 0.15 0.1 --fixed "bicho:beta=64,lookahead=20" "fut:beta=4,lookahead=1" \\
        --seeds 0 1 2 3 4 5 6 7 8 9 --workers 2 --out runs/gates_vs_nskip_cartpole

(docs/results.md has the exact commands of the committed tables.)

Three phases, each resumable (finished work is appended to a jsonl file in
``--out`` and skipped when the command is run again):

1. **Calibration.** Every gate first learns from the model and its
   pre-training data, as in Experiment I
   (:func:`torchrl_aui.experiments.pretrained_gate`: FSA takes its step-0
   error distribution from it). ``--set`` replaces planner sizes of the
   checkpoint's preset, as in ``torchrl-aui exp1``. For every gate family (a
   spec without its threshold) and target rate, :func:`~torchrl_aui.experiments.calibrate_threshold` picks the
   threshold on ``--calibration-episodes`` episodes per iteration drawn from
   seed ``--calibration-seed``; no reward is looked at
   (``calibration.jsonl``). With ``--grid v1 v2 ...`` each family is run
   once at every grid threshold instead (``grid.jsonl``), and each target
   gets the grid threshold that :func:`~torchrl_aui.gates.pooled_threshold`
   chooses from all of them: a search per target stops at the first value
   within the tolerance, which can lie beyond a cliff that the rate does not
   show (FSA on Cartpole). ``--grid-gates`` limits the grid to some of the
   families (thresholds of different gates have different scales); the
   others are searched per target.
2. **Episodes.** PETS, N-Skip for every ``--nskip`` n, each calibrated gate
   and each ``--fixed`` spec (a gate with its threshold set, e.g. the paper's
   rows at the paper's β, or a budgeted gate, ``spread:budget=0.2``, which
   needs no calibration and is a row of its family's budget curve) run on
   the same episodes, one per seed of the
   ``--seeds`` list (env seed 10000 + seed, :func:`torchrl_aui.experiments.run_episode`
   of Experiment I; ``episodes.jsonl``).
3. **Report.** Every gate row is compared with N-Skip at its own mean
   replanning rate, interpolated between the two N-Skip settings around it,
   paired by seed, with Student's t interval on the mean difference
   (:func:`torchrl_aui.analysis.paired_vs_nskip`). Writes ``table.csv``,
   ``table.md`` and ``reward_vs_rate.png``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import re
from collections import defaultdict
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl_aui.analysis import paired_vs_nskip
from torchrl_aui.experiments import (PAPER, PLANNER_FIELDS, calibrate_threshold, check_planner, parse_overrides,
                                     pretrained, pretrained_gate, run_episode)
from torchrl_aui.factory import make_planner
from torchrl_aui.gates import GATES, gate_label, make_gate, parse_gate_spec, pooled_threshold
from torchrl_aui.experiments import EPISODE_SCHEMA
from torchrl_aui.io import NUMBER, FolderLock, append_jsonl, read_json, read_jsonl
from torchrl_aui.tasks import make_env

CALIBRATION_RECORD = {"family": str, "target": NUMBER, "threshold": NUMBER, "calibration_rate": NUMBER,
                      "episodes": int, "history": list, "spec": str}
"""The fields every record of ``calibration.jsonl`` and ``grid.jsonl`` holds."""

COLUMNS = ("method", "target_rate", "seeds", "replan_rate", "reward_mean", "reward_std", "nskip_reward_mean",
           "diff_mean", "diff_ci_low", "diff_ci_high", "threshold", "nskip_rates", "label",
           "early_rate", "late_rate", "early_reward", "late_reward", "wins")


def phases(episodes: list[dict], split: int) -> dict:
    """Replanning rate and reward per step before and after step ``split``, over the episodes."""
    out = {}
    for name, part in (("early", slice(0, split)), ("late", slice(split, None))):
        flags = [c == "1" for e in episodes for c in e["replanned"][part]]
        rewards = [w for e in episodes for w in e.get("rewards", [])[part]]
        out[f"{name}_rate"] = sum(flags) / len(flags) if flags else float("nan")
        out[f"{name}_reward"] = sum(rewards) / len(rewards) if rewards else float("nan")
    return out


def with_threshold(family: str, value) -> str:
    """``family`` (a spec without its threshold) with the threshold set: a full gate spec."""
    name, params = parse_gate_spec(family)
    params = {GATES[name].threshold_name: value, **params}
    return name + ":" + ",".join(f"{k}={v}" for k, v in params.items())


def calibrate(checkpoint: str, family: str, target: float, planner_cfg: dict, episodes: int, iterations: int,
              seed: int, initial: float, tol: float = 0.02) -> dict:
    """One (family, target) calibration; returns its record."""
    torch.set_num_threads(1)
    w = pretrained(checkpoint)
    preset = w.preset.replace(**planner_cfg)
    planner = make_planner(w.task, w.model, preset)
    name, params = parse_gate_spec(family)
    thr = GATES[name].threshold_name

    def factory(value):
        return pretrained_gate((name, {**params, thr: value}), checkpoint)

    res = calibrate_threshold(make_env(w.task), planner, factory,
                              target, initial=initial, steps=preset.task_horizon, episodes=episodes,
                              iterations=iterations, tol=tol, seed=seed)
    value = float(f"{res.threshold:.4g}")
    return {"family": family, "target": target, "threshold": value, "calibration_rate": res.rate,
            "episodes": episodes, "initial": initial, "history": res.history, "spec": with_threshold(family, value)}


def grid_calibrations(args, planner_cfg: dict, out: Path, done: set) -> list[dict]:
    """``--grid``: the rate at every grid threshold, then each target's threshold by :func:`pooled_threshold`.

    Every grid value is run once on the calibration episodes (``grid.jsonl``,
    resumable); the records of the chosen thresholds are appended to
    ``calibration.jsonl`` and returned.
    """
    grid_log = out / "grid.jsonl"
    measured = read_jsonl(grid_log, what="grid log", schema=CALIBRATION_RECORD)
    have = {(g["family"], g["initial"]) for g in measured}
    todo = [(args.checkpoint, fam, 0.5, planner_cfg, args.calibration_episodes, 1, args.calibration_seed, value,
             args.tolerance) for fam in grid_families(args) for value in args.grid if (fam, value) not in have]
    for rec in tqdm(_pool_map(_calibrate_star, todo, args.workers), total=len(todo), desc="grid"):
        measured.append(rec)
        append_jsonl(grid_log, rec)
    chosen = []
    for fam in grid_families(args):
        points = [tuple(g["history"][0]) for g in measured if g["family"] == fam]
        for target in args.targets:
            if (fam, target) in done:
                continue
            value, rate = pooled_threshold(points, target)
            rec = {"family": fam, "target": target, "threshold": value, "calibration_rate": rate,
                   "episodes": args.calibration_episodes, "initial": None, "history": sorted(points),
                   "spec": with_threshold(fam, value), "rule": "grid, pooled_threshold"}
            append_jsonl(out / "calibration.jsonl", rec)
            chosen.append(rec)
    return chosen


def grid_families(args) -> list[str]:
    """The families that ``--grid`` calibrates: ``--grid-gates``, or every ``--gates`` family when it is empty."""
    return args.grid_gates or (args.gates if args.grid else [])


def _calibrate_star(args):
    return calibrate(*args)


def _pool_map(fn, tasks, workers):
    if workers > 1 and len(tasks) > 1:
        pool = mp.get_context("spawn").Pool(workers)
        try:
            yield from pool.imap_unordered(fn, tasks)
        finally:
            pool.close()
            pool.join()
    else:
        yield from map(fn, tasks)


def report(out: Path, calibrations: list[dict], episodes: list[dict], fixed_specs: list[str],
           nskip_specs: list[str], task_name: str, split: int = 50) -> list[dict]:
    """The CSV, markdown table and figure from the finished episodes; returns the rows."""
    by_spec = defaultdict(list)
    for e in episodes:
        by_spec[e["spec"]].append(e)
    nskip = [e for s in ["baseline", *nskip_specs] for e in by_spec[s]]
    rows = []

    def row(method, target, spec, threshold):
        eps = by_spec.get(spec)
        if not eps:
            return
        cmp = paired_vs_nskip(eps, nskip)
        rows.append({"method": method, "target_rate": target, "threshold": threshold, "label": gate_label(spec),
                     **{k: v for k, v in cmp.items() if k not in ("nskip_between", "diffs")},
                     "nskip_rates": "{:.3f}-{:.3f}".format(*cmp["nskip_between"]),
                     "wins": f"{sum(d > 0 for d in cmp['diffs'])}/{len(cmp['diffs'])}", **phases(eps, split)})

    row("baseline", 1.0, "baseline", "")
    for c in sorted(calibrations, key=lambda c: (c["family"], -c["target"])):
        row(c["family"], c["target"], c["spec"], c["threshold"])
    for spec in fixed_specs:
        name, params = parse_gate_spec(spec)
        if "budget" in params:
            family = ",".join([name, *(f"{k}={v}" for k, v in params.items() if k != "budget")])
            row(family.replace(",", ":", 1) + " (budget)", params["budget"], spec, "")
        else:
            row(spec + " (fixed)", "", spec, params.get(GATES[name].threshold_name, ""))
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    md = [f"| method | target | β / c | seeds | rate | reward | N-Skip at that rate | difference [95 % CI] | "
          f"seeds won | rate before / after step {split} |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if math.isnan(r["diff_mean"]):
            nskip_col, diff_col = "outside N-Skip's rates", ""
        else:
            nskip_col = f"{r['nskip_reward_mean']:.1f}"
            diff_col = f"{r['diff_mean']:+.1f} [{r['diff_ci_low']:+.1f}, {r['diff_ci_high']:+.1f}]"
        md.append(f"| {r['method']} | {fmt(r['target_rate'])} | {r['threshold']} | {r['seeds']} | "
                  f"{r['replan_rate']:.3f} | {r['reward_mean']:.1f} ± {r['reward_std']:.1f} | "
                  f"{nskip_col} | {diff_col} | {r['wins']} | {r['early_rate']:.2f} / {r['late_rate']:.2f} |")
    (out / "table.md").write_text("\n".join(md) + "\n")
    plot(out, rows, by_spec, nskip_specs, PAPER.get(task_name, {}))
    return rows


#: the differences panel is linear within this many reward units of 0 and logarithmic beyond
DIFF_LINEAR = 5.0


def _families(rows: list[dict]) -> dict[str, list[dict]]:
    """The non-baseline rows by method, each family sorted by replanning rate."""
    families = defaultdict(list)
    for r in rows:
        if r["method"] != "baseline":
            families[r["method"]].append(r)
    return {fam: sorted(rs, key=lambda r: r["replan_rate"]) for fam, rs in families.items()}


def _rate_axis(ax) -> None:
    from matplotlib.ticker import NullFormatter

    ax.set_xscale("log")
    ax.set_xticks([5, 10, 15, 20, 30, 40, 50, 100])
    ax.set_xticklabels(["5", "10", "15", "20", "30", "40", "50", "100"])
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("replanning rate [% of steps] (log)")
    ax.grid(alpha=0.3)


#: the threshold part of a paper row name after its family prefix (``4`` in ``FUT01β4``, ``0.50`` in ``FSA0.50``)
_PAPER_LEVEL = re.compile(r"\d+(?:\.\d+)?")


def _paper_families(families: dict) -> dict[str, str]:
    """The paper's row-name prefix of each family (``FSA``, ``FUT01β``, ``BICHO20β``), first family first."""
    prefixes = {}
    for fam in families:
        match = re.match(r"[A-Z]+(\d+)?", gate_label(fam.removesuffix(" (fixed)").removesuffix(" (budget)")))
        prefixes.setdefault(match.group(0) + ("β" if match.group(1) else ""), fam)
    return prefixes


def _style(fam: str, n: int) -> dict:
    fixed, budget = fam.endswith("(fixed)"), fam.endswith("(budget)")
    return {"marker": "*" if fixed else "D" if budget else "o", "ms": 6 if fixed else 4, "capsize": 2,
            "ls": ("--" if budget else "-") if n > 1 else "none"}


def _draw_rewards(ax, families: dict, colors: dict, by_spec: dict, nskip_specs: list[str], paper: dict) -> None:
    import numpy as np

    pts = []
    for spec in ["baseline", *nskip_specs]:
        eps = by_spec.get(spec)
        if eps:
            pts.append((np.mean([e["replans"] / e["steps"] for e in eps]), np.mean([e["reward"] for e in eps]),
                        np.std([e["reward"] for e in eps])))
    pts.sort()
    if pts:
        x, y, s = map(np.array, zip(*pts))
        ax.plot(x * 100, y, "k--s", ms=4, label="N-Skip (ours)")
        ax.fill_between(x * 100, y - s, y + s, color="k", alpha=0.08)
    for fam, rs in families.items():
        ax.errorbar([r["replan_rate"] * 100 for r in rs], [r["reward_mean"] for r in rs],
                    yerr=[r["reward_std"] for r in rs], color=colors[fam], label=fam, **_style(fam, len(rs)))
    pn = sorted((v[3], v[0]) for k, v in paper.items() if k.startswith(("NSKIP", "Baseline")))
    if pn:
        ax.plot([p[0] * 100 for p in pn], [p[1] for p in pn], ":", color="gray", marker="s", ms=3,
                label="N-Skip (paper)")
    drawn = []
    for prefix, fam in _paper_families(families).items():
        pts = sorted((v[3] * 100, v[0]) for k, v in paper.items()
                     if k.startswith(prefix) and _PAPER_LEVEL.fullmatch(k[len(prefix):]))
        if pts:
            ax.plot(*zip(*pts), ":P", ms=6, lw=1, color=colors[fam], mfc="none",
                    label=f"{prefix.rstrip('β')} (paper)")
            drawn.append(prefix)
    for key in ("FUT01β4", "BICHO20β64"):
        if key in paper and key.startswith(tuple(drawn)):
            ax.annotate(f"{key} (paper)", (paper[key][3] * 100, paper[key][0]), fontsize=7,
                        xytext=(4, -10), textcoords="offset points")
    _rate_axis(ax)
    ax.set_ylabel("episode reward (mean ± std over paired seeds)")


def _draw_differences(ax, families: dict, colors: dict) -> None:
    from matplotlib.ticker import NullFormatter

    ax.axhline(0.0, color="k", lw=1, ls="--", label="N-Skip at the same rate")
    for fam, rs in families.items():
        rs = [r for r in rs if not math.isnan(r["diff_mean"])]
        if not rs:
            continue
        below = [r["diff_mean"] - r["diff_ci_low"] for r in rs]
        above = [r["diff_ci_high"] - r["diff_mean"] for r in rs]
        ax.errorbar([r["replan_rate"] * 100 for r in rs], [r["diff_mean"] for r in rs], yerr=[below, above],
                    color=colors[fam], label=fam, **_style(fam, len(rs)))
    _rate_axis(ax)
    ax.set_yscale("symlog", linthresh=DIFF_LINEAR)
    low, high = ax.get_ylim()
    ticks = [t for t in (-300, -100, -30, -10, -5, -2, 0, 2, 5, 10, 30, 100) if low <= t <= high]
    ax.set_yticks(ticks)
    ax.set_yticklabels([f"{t:+d}" if t else "0" for t in ticks])
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_ylabel("reward minus N-Skip's at the same rate (paired, 95 % CI;\n"
                  f"linear within ±{DIFF_LINEAR:g}, log beyond)")


def plot(out: Path, rows: list[dict], by_spec: dict, nskip_specs: list[str], paper: dict) -> None:
    """``reward_vs_rate.png``: rewards against the rate, and each gate's paired difference from N-Skip."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = _families(rows)
    colors = {fam: f"C{i % 10}" for i, fam in enumerate(families)}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [3, 2]})
    _draw_rewards(axes[0], families, colors, by_spec, nskip_specs, paper)
    _draw_differences(axes[1], families, colors)
    axes[0].set_title("gates at calibrated rates against N-Skip")
    axes[0].legend(fontsize=6.5, loc="lower right")
    axes[1].set_title("paired difference from N-Skip (> 0: the gate is better)")
    fig.tight_layout()
    fig.savefig(out / "reward_vs_rate.png", dpi=120)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--seeds`` a list, ``--gates`` the families, ``--set`` as in ``torchrl-aui exp1``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE", dest="sets",
                   help="planner sizes replacing the checkpoint preset's, e.g. population=200 elites=20; "
                        f"keys: {', '.join(PLANNER_FIELDS)}")
    p.add_argument("--gates", nargs="*", default=[], help="gate families: specs without their threshold")
    p.add_argument("--targets", type=float, nargs="+", default=[0.4, 0.3, 0.2, 0.15, 0.1])
    p.add_argument("--fixed", nargs="*", default=[],
                   help="full gate specs run as they are, without calibration (e.g. the paper's rows)")
    p.add_argument("--nskip", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 14])
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), metavar="SEED",
                   help="episode seeds, a list, one episode per setting and seed (env seed 10000 + seed; "
                        "default: 0 1 ... 9)")
    p.add_argument("--calibration-episodes", type=int, default=4)
    p.add_argument("--calibration-iterations", type=int, default=5)
    p.add_argument("--calibration-seed", type=int, default=0)
    p.add_argument("--tolerance", type=float, default=0.02, help="calibration stops within this of the target")
    p.add_argument("--initial", type=float, default=1.0, help="first threshold tried by every calibration")
    p.add_argument("--grid", type=float, nargs="*", default=[],
                   help="instead of a search per target: run every family once at each of these thresholds on "
                        "the calibration episodes and choose each target's by a monotone fit of all of them")
    p.add_argument("--grid-gates", nargs="*", default=[],
                   help="the --gates families that --grid calibrates (default: all); the others are searched "
                        "per target")
    p.add_argument("--initial-from", default=None,
                   help="beta_for_rate.csv of benchmarks/gate_readings.py: its open-loop threshold for a family "
                        "and target, where it has one, is the first one tried")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--phase-split", type=int, default=50,
                   help="the table splits replanning and reward at this step (Cartpole: the swing-up is over by 50)")
    p.add_argument("--out", default="runs/gates_vs_nskip")
    p.add_argument("--csv", default=None, help="also write the table to this path")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        planner_cfg = check_planner(parse_overrides(args.sets, PLANNER_FIELDS))
    except ValueError as err:
        p.error(str(err))
    if set(args.grid_gates) - set(args.gates):
        p.error(f"--grid-gates {sorted(set(args.grid_gates) - set(args.gates))} are not among --gates")
    if args.grid_gates and not args.grid:
        p.error("--grid-gates needs --grid values")
    for family in args.gates:  # fail early on a bad spec
        make_gate(with_threshold(family, args.grid[0] if family in grid_families(args) else args.initial))
    for spec in args.fixed:
        make_gate(spec)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out, "gates_vs_nskip"):
        _run(args, planner_cfg, out)


def _run(args, planner_cfg: dict, out: Path) -> None:
    """Calibration, episodes and the report into ``out``, which this process holds."""
    config = {"checkpoint": args.checkpoint, "planner": planner_cfg}
    cfg_path = out / "config.json"
    if cfg_path.exists() and read_json(cfg_path, what="sweep config") != config:
        raise SystemExit(f"{out} holds results of {cfg_path.read_text()}; use another --out for {config}")
    cfg_path.write_text(json.dumps(config))
    cal_log = out / "calibration.jsonl"
    calibrations = read_jsonl(cal_log, what="calibration log", schema=CALIBRATION_RECORD)
    done = {(c["family"], c["target"]) for c in calibrations}
    guesses = {}
    if args.initial_from:
        for row in csv.DictReader(open(args.initial_from)):
            for key, value in row.items():
                if key.startswith("beta_") and value not in ("", "nan"):
                    guesses[row["reading"], float(key[5:])] = float(value)
    if args.grid:
        calibrations += grid_calibrations(args, planner_cfg, out, done)
    todo = [(args.checkpoint, fam, t, planner_cfg, args.calibration_episodes, args.calibration_iterations,
             args.calibration_seed, guesses.get((fam, t), args.initial), args.tolerance)
            for fam in args.gates for t in args.targets if (fam, t) not in done and fam not in grid_families(args)]
    for rec in tqdm(_pool_map(_calibrate_star, todo, args.workers), total=len(todo), desc="calibration"):
        calibrations.append(rec)
        append_jsonl(cal_log, rec)
        tqdm.write(f"{rec['family']} target {rec['target']:.2f}: {rec['spec']} rate {rec['calibration_rate']:.3f}")

    nskip_specs = [f"nskip:n={n}" for n in args.nskip]
    wanted = [c["spec"] for c in calibrations if c["family"] in args.gates and c["target"] in args.targets]
    specs = list(dict.fromkeys(["baseline", *nskip_specs, *wanted, *args.fixed]))
    ep_log = out / "episodes.jsonl"
    episodes = read_jsonl(ep_log, what="episode log", schema=EPISODE_SCHEMA)
    have = {(e["spec"], e["seed"]) for e in episodes}
    seeds = list(dict.fromkeys(args.seeds))
    todo = [{"checkpoint": args.checkpoint, "spec": s, "seed": seed, "planner": planner_cfg} for s in specs
            for seed in seeds if (s, seed) not in have]
    bar = tqdm(_pool_map(run_episode, todo, args.workers), total=len(todo), desc="episodes")
    for rec in bar:
        episodes.append(rec)
        append_jsonl(ep_log, rec)
        bar.set_postfix_str(f"{rec['label']} seed {rec['seed']}: {rec['reward']:.1f}, {rec['replans']} replans")
    chosen = [c for c in calibrations if c["family"] in args.gates and c["target"] in args.targets]
    report(out, chosen, [e for e in episodes if e["spec"] in specs and e["seed"] in seeds], args.fixed,
           nskip_specs, pretrained(args.checkpoint).task.name, args.phase_split)
    if args.csv:
        Path(args.csv).write_text((out / "table.csv").read_text())
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
