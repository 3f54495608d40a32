"""Budgets online: every planner episode's replanning rate against its target, and budgeted gates against N-Skip.

    torchrl-aui exp2 --task pets_cartpole --preset cpu --episodes 15 --seeds 0 1 2 3 4 \\
        --gates baseline nskip:n=4 nskip:n=9 spread:budget=0.2 spread:budget=0.1 fsa:budget=0.2 \\
        --out runs/budget_cartpole --workers 2
    python benchmarks/budget_online.py --runs runs/budget_cartpole --task pets_cartpole \\
        --out docs/results/budget_online/cartpole --csv docs/results/budget_online.csv

``--runs`` takes one or more folders of Experiment II runs (``<label>/seed<k>/metrics.csv``;
``decisions.jsonl`` beside it, for the rate before and after ``--split``). A
method's seeds may lie in several folders (more seeds run later, elsewhere);
a seed found in several is read from the one with the most planner episodes,
the first of those on a tie. Every method is
compared with PETS (``Baseline``), and a budget ``<GATE>@<rate>`` with
N-Skip at that rate (``NSKIP<1/rate - 1>``) over the second half of the
planner episodes, paired by seed and episode (both meet the same start state
and goal there). One row per (task, method, target rate) replaces this
task's rows of ``--csv``:

* ``replan_rate``: over all planner episodes and seeds;
* ``rate_err_max``: the largest ``|episode rate - target|`` after the first
  ``--burn-in`` planner episodes, over every seed;
* ``seeds``: the method's seeds with a finished run; the comparisons with
  PETS (``reward_ratio``, ``flops_ratio``, ``wall_ratio``, ``headroom``)
  use those of them that PETS ran too (left empty where PETS ran none of
  them, as on held-out seeds that only N-Skip and the gates ran; then
  ``--episodes`` is required), the one with N-Skip those that N-Skip ran;
* ``reward_ratio``: the mean over seeds of the best episode, over PETS'
  (for costs, PETS' over the method's: higher is better);
* ``diff_vs_nskip``, ``diff_ci_low``, ``diff_ci_high``: the paired mean
  difference from N-Skip at the same rate and its 95 % interval over the
  (seed, episode) pairs; ``seed_ci_low``, ``seed_ci_high``: the interval
  over the seeds' mean differences, wider, as the episodes of one seed are
  not independent;
* ``flops_ratio``, ``wall_ratio``: planning FLOPs (planner and gate) and
  wall time of the whole run, over PETS';
* ``early_rate``, ``late_rate``: the rate before and from step ``--split``
  after the burn-in;
* ``headroom``, ``headroom_ci_low``, ``headroom_ci_high``, on N-Skip's rows:
  PETS' paired mean difference from this N-Skip over the second half, with
  its 95 % interval: what a gate at that rate wins if it plays as well as
  PETS, beside which ``diff_vs_nskip`` and its interval can be read.

Writes ``table.md``, ``budget_online.png`` (rate and reward by episode) and
``provenance.json`` (this machine's CPU and package versions) to ``--out``;
with ``--keep-runs``, a copy of every reported (finished) run's ``metrics.csv``,
``decisions.jsonl`` and ``config.json`` under ``--out/runs``, the first two cut
at the reported planner episodes, from which the command reruns (``--runs
<out>/runs``).
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np

from torchrl_aui.analysis import mean_interval, paired_episodes, relative_reward
from torchrl_aui.io import provenance

COLUMNS = ("task", "method", "target_rate", "seeds", "replan_rate", "rate_err_max", "reward_ratio", "diff_vs_nskip",
           "diff_ci_low", "diff_ci_high", "flops_ratio", "seed_ci_low", "seed_ci_high", "wall_ratio", "early_rate",
           "late_rate", "best_reward", "headroom", "headroom_ci_low", "headroom_ci_high")
_BUDGET = re.compile(r"@(\d*\.?\d+)")
_NSKIP = re.compile(r"NSKIP(\d+)")


def target_of(label: str) -> float | None:
    """The target rate of a method label: ``SPREAD@0.2`` -> 0.2, ``NSKIP4`` -> 0.2, ``Baseline`` -> 1.0, else None."""
    match = _BUDGET.search(label)
    if match:
        return float(match.group(1))
    if label == "Baseline":
        return 1.0
    match = _NSKIP.fullmatch(label)
    return 1.0 / (int(match.group(1)) + 1) if match else None


def read_method(folder: Path) -> dict[int, dict]:
    """``{seed: {"rows": metrics rows, "replanned": per-iteration strings, "path": the run}}`` of a method's folder."""
    out = {}
    for run in sorted(folder.glob("seed*")):
        path = run / "metrics.csv"
        if not path.exists():
            continue
        with open(path) as f:
            rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
        decisions = run / "decisions.jsonl"
        replanned = ({json.loads(line)["iteration"]: json.loads(line)["replanned"]
                      for line in decisions.read_text().splitlines()} if decisions.exists() else {})
        out[int(run.name[4:])] = {"rows": rows, "replanned": replanned, "path": run}
    return out


def read_methods(roots: list[Path]) -> dict[str, dict[int, dict]]:
    """Every method's runs by label and seed, each seed's longest run, the first of ``roots`` on a tie."""
    methods: dict[str, dict[int, dict]] = {}
    for root in roots:
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            for seed, run in read_method(folder).items():
                kept = methods.setdefault(folder.name, {}).get(seed)
                if kept is None or len(run["rows"]) > len(kept["rows"]):
                    methods[folder.name][seed] = run
    return methods


def row_of(task: str, label: str, runs: dict[int, dict], methods: dict, episodes: int, burn_in: int,
           split: int) -> dict:
    target = target_of(label)
    base = methods.get("Baseline", {})
    finished = sorted(s for s in runs if len(runs[s]["rows"]) > episodes)
    seeds = [s for s in finished if s in base and len(base[s]["rows"]) > episodes]
    rows = {s: runs[s]["rows"][: episodes + 1] for s in finished}
    base_rows = {s: base[s]["rows"][: episodes + 1] for s in seeds}
    rates = [r["replans"] / r["steps"] for s in finished for r in rows[s][1:]]
    late = [r["replans"] / r["steps"] for s in finished for r in rows[s][1 + burn_in:]]
    best_of = lambda rr, ss: float(np.mean([max(r["episode_reward"] for r in rr[s][1:]) for s in ss]))  # noqa: E731
    flops = lambda rr: sum(r["plan_flops"] + r["gate_flops"] for r in rr[1:])  # noqa: E731
    wall = lambda rr: sum(r["iteration_time"] for r in rr)  # noqa: E731
    out = {"task": task, "method": label, "target_rate": "" if target is None else target, "seeds": len(finished),
           "replan_rate": float(np.mean(rates)),
           "rate_err_max": "" if target is None else max(abs(x - target) for x in late),
           "best_reward": best_of(rows, seeds or finished), "reward_ratio": "", "flops_ratio": "", "wall_ratio": ""}
    if seeds:
        def over_pets(total) -> float:
            return float(np.mean([total(rows[s]) for s in seeds]) / np.mean([total(base_rows[s]) for s in seeds]))

        out.update(reward_ratio=relative_reward(out["best_reward"], best_of(base_rows, seeds)),
                   flops_ratio=over_pets(flops), wall_ratio=over_pets(wall))
    early_late = [(d[:split], d[split:]) for s in finished for k, d in runs[s]["replanned"].items()
                  if burn_in < k <= episodes and d]
    out["early_rate"] = (float(np.mean([e.count("1") / len(e) for e, _ in early_late])) if early_late else "")
    out["late_rate"] = (float(np.mean([x.count("1") / len(x) for _, x in early_late])) if early_late else "")
    nskip = None if target is None or target >= 1.0 else f"NSKIP{round(1 / target) - 1}"
    for key in ("diff_vs_nskip", "diff_ci_low", "diff_ci_high", "seed_ci_low", "seed_ci_high", "headroom",
                "headroom_ci_low", "headroom_ci_high"):
        out[key] = ""
    first = episodes // 2 + 1
    if _NSKIP.fullmatch(label) and seeds:
        headroom = paired_episodes(base_rows, {s: rows[s] for s in seeds}, first=first)
        out.update(headroom=headroom["diff_mean"], headroom_ci_low=headroom["diff_ci_low"],
                   headroom_ci_high=headroom["diff_ci_high"])
    if nskip in methods and "@" in label:
        other = {s: methods[nskip][s]["rows"][: episodes + 1] for s in finished
                 if s in methods[nskip] and len(methods[nskip][s]["rows"]) > episodes}
        paired = paired_episodes({s: rows[s] for s in other}, other, first=first)
        per_seed = [float(np.mean([rows[s][k]["episode_reward"] - other[s][k]["episode_reward"]
                                   for k in range(first, episodes + 1)])) for s in finished if s in other]
        out.update(diff_vs_nskip=paired["diff_mean"], diff_ci_low=paired["diff_ci_low"],
                   diff_ci_high=paired["diff_ci_high"])
        _, out["seed_ci_low"], out["seed_ci_high"] = mean_interval(per_seed)
    return out


def markdown(rows: list[dict], episodes: int, split: int) -> str:
    fmt = lambda v, spec: "" if v == "" else format(v, spec)  # noqa: E731
    lines = [f"| method | target | seeds | rate | max \\|rate − target\\| | best / PETS' | Δ N-Skip, episodes "
             f"{episodes // 2 + 1}-{episodes} [95 % CI] | over seeds | FLOPs / PETS | wall / PETS | "
             f"rate before / from step {split} |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        diff = "" if r["diff_vs_nskip"] == "" else (f"{r['diff_vs_nskip']:+.2f} [{r['diff_ci_low']:+.2f}, "
                                                    f"{r['diff_ci_high']:+.2f}]")
        seeds = "" if r["seed_ci_low"] == "" else f"[{r['seed_ci_low']:+.2f}, {r['seed_ci_high']:+.2f}]"
        phases = "" if r["early_rate"] == "" else f"{r['early_rate']:.2f} / {r['late_rate']:.2f}"
        lines.append(f"| {r['method']} | {fmt(r['target_rate'], 'g')} | {r['seeds']} | {r['replan_rate']:.3f} | "
                     f"{fmt(r['rate_err_max'], '.3f')} | {fmt(r['reward_ratio'], '.3f')} | {diff} | {seeds} | "
                     f"{fmt(r['flops_ratio'], '.3f')} | {fmt(r['wall_ratio'], '.3f')} | {phases} |")
    headroom = [r for r in rows if r["headroom"] != ""]
    if headroom:
        lines += ["", f"PETS above N-Skip, episodes {episodes // 2 + 1}-{episodes} (what a gate at that rate wins "
                  "if it plays as PETS does):", "", "| N-Skip | rate | PETS − N-Skip [95 % CI] |", "|---|---|---|"]
        lines += [f"| {r['method']} | {r['target_rate']:g} | {r['headroom']:+.2f} [{r['headroom_ci_low']:+.2f}, "
                  f"{r['headroom_ci_high']:+.2f}] |" for r in headroom]
    return "\n".join(lines) + "\n"


def plot(methods: dict, labels: list[str], episodes: int, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (rate_ax, reward_ax) = plt.subplots(2, 1, figsize=(7, 8), sharex=True)
    for i, label in enumerate(labels):
        by_seed = [m["rows"][1: episodes + 1] for m in methods[label].values() if len(m["rows"]) > episodes]
        x = np.arange(1, episodes + 1)
        rate = np.array([[r["replans"] / r["steps"] for r in rows] for rows in by_seed])
        reward = np.array([[r["episode_reward"] for r in rows] for rows in by_seed])
        style = {"color": f"C{i}", "ls": "--" if "@" not in label and label != "Baseline" else "-"}
        rate_ax.plot(x, rate.mean(0), marker="o", ms=3, label=label, **style)
        rate_ax.fill_between(x, rate.min(0), rate.max(0), color=f"C{i}", alpha=0.12)
        reward_ax.plot(x, reward.mean(0), marker="o", ms=3, label=label, **style)
        target = target_of(label)
        if "@" in label:
            rate_ax.axhline(target, color=f"C{i}", lw=0.8, ls=":")
    rate_ax.set_yscale("log")
    rate_ax.set_ylabel("replanning rate (mean, band: min-max over seeds)")
    rate_ax.grid(alpha=0.3, which="both")
    rate_ax.legend(fontsize=7, ncol=2)
    rate_ax.set_title(title)
    reward_ax.set_xlabel("planner episode")
    reward_ax.set_ylabel("episode reward (mean over seeds)")
    reward_ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def keep_run(run: Path, target: Path, episodes: int) -> None:
    """Copies ``run``'s metrics, decisions (iterations 0..``episodes``) and ``config.json`` to ``target``.

    A run that went on past the reported episodes (one still training) is
    kept as it was when it had ``episodes`` planner episodes; ``config.json``
    is copied as it is.
    """
    target.mkdir(parents=True, exist_ok=True)
    # the trainer writes both files whole, one line per iteration from 0 in order (metrics.csv under a header)
    for name, lines in (("metrics.csv", episodes + 2), ("decisions.jsonl", episodes + 1)):
        if (run / name).exists():
            (target / name).write_bytes(b"".join((run / name).read_bytes().splitlines(keepends=True)[:lines]))
    if (run / "config.json").exists():
        shutil.copyfile(run / "config.json", target / "config.json")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, help="folders of Experiment II runs")
    p.add_argument("--task", required=True, help="the task's name in the CSV")
    p.add_argument("--methods", nargs="*", default=None, help="method labels to report (default: all found)")
    p.add_argument("--episodes", type=int, default=None, help="planner episodes per run (default: the baseline's)")
    p.add_argument("--burn-in", type=int, default=3, help="planner episodes left out of rate_err_max")
    p.add_argument("--split", type=int, default=30, help="the step that splits the early and late rate")
    p.add_argument("--out", required=True, help="folder of table.md and budget_online.png")
    p.add_argument("--csv", default=None, help="the CSV whose rows of --task are replaced")
    p.add_argument("--keep-runs", action="store_true", help="copy the reported runs' records to --out/runs")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    methods = read_methods([Path(r) for r in args.runs])
    if "Baseline" not in methods and args.episodes is None:
        raise SystemExit(f"no Baseline (PETS) runs in {args.runs}: give --episodes (the PETS columns stay empty)")
    episodes = args.episodes or min(len(m["rows"]) for m in methods["Baseline"].values()) - 1
    labels = args.methods or list(methods)
    unknown = sorted(set(labels) - set(methods))
    if unknown:
        raise SystemExit(f"no runs of {unknown} in {args.runs}; found {sorted(methods)}")
    rows = [row_of(args.task, label, methods[label], methods, episodes, args.burn_in, args.split)
            for label in labels]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(markdown(rows, episodes, args.split))
    (out / "provenance.json").write_text(json.dumps(provenance(), indent=2) + "\n")
    if args.keep_runs:
        for label in dict.fromkeys([*labels, "Baseline"]):
            for record in methods.get(label, {}).values():
                run = record["path"]
                target = out / "runs" / label / run.name
                if target.resolve() == run.resolve() or len(record["rows"]) <= episodes:
                    continue
                keep_run(run, target, episodes)
    plot(methods, labels, episodes, out / "budget_online.png", f"{args.task}: {episodes} planner episodes")
    if args.csv:
        path = Path(args.csv)
        kept = []
        if path.exists():
            with open(path) as f:
                kept = list(csv.DictReader(f))
        tasks = list(dict.fromkeys([r["task"] for r in kept] + [args.task]))
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(COLUMNS))
            writer.writeheader()
            for task in tasks:
                writer.writerows(rows if task == args.task else [r for r in kept if r["task"] == task])
    print((out / "table.md").read_text(), end="")
    return rows


if __name__ == "__main__":
    main()
