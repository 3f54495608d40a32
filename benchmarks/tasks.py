"""PETS against a random policy on the PETS tasks, cpu preset, short fixed budget.

    python benchmarks/tasks.py --tasks pets_reacher pets_pusher pets_halfcheetah --seeds 0

For every task and seed this runs :func:`torchrl_aui.training.train` with the
task's ``cpu`` preset for a fixed number of planner episodes (after the one
random episode that ``train`` always collects first) and compares the best
planner episode with a random policy. The random policy's reward
distribution is estimated from episode 0 of every seed plus
``--random-episodes`` extra uniformly random episodes per seed
(``make_env(task, seed=...).rollout(task_horizon)`` under seeds that no
training episode uses). A task *clearly beats random* when its best planner
episode is above both ``random mean + 3 random std`` and the best random
episode, for every seed.

Writes ``docs/results/tasks_benchmark.{md,csv,png}``: the summary table (md
and csv, one row per task) and the reward of every episode against the
random band. ``pets_cartpole`` is not trained here: when
``docs/results/pets_cartpole_learning.csv`` (from
``benchmarks/learning_cartpole.py``) exists, its rows are read and put in the
table with a fresh random baseline.

Preset fields can be changed per task with ``--set TASK:FIELD=VALUE ...``
(e.g. ``--set pets_halfcheetah:task_horizon=300 pets_reacher:epochs=10``;
the values are read as by ``torchrl-aui train --set``); the table states
every override. ``--seeds`` is a list of seeds, as everywhere.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

from torchrl_aui.cli import PRESET_FIELDS
from torchrl_aui.experiments.options import parse_overrides
from torchrl_aui.io import read_json
from torchrl_aui.tasks import get_task, make_env
from torchrl_aui.training import train

TASKS = ("pets_reacher", "pets_pusher", "pets_halfcheetah")
EPISODES = {"pets_reacher": 8, "pets_pusher": 8, "pets_halfcheetah": 5}
"""Planner episodes per task (after the random one): sized so that the three
tasks take about 30 min per seed of one thread on a shared 2-core machine
(HalfCheetah, 1000 steps an episode, is 3/4 of it; 2 planner episodes were not enough)."""
CARTPOLE_CSV = "docs/results/pets_cartpole_learning.csv"
STD_MARGIN = 3.0
SUMMARY_FIELDS = (
    "task", "seeds", "planner_episodes", "steps_per_episode", "overrides", "random_n", "random_mean",
    "random_std", "random_max", "random_threshold", "best_planner", "worst_seed_best_planner",
    "last_planner_mean", "beats_random", "first_beating_episode", "first_beating_wall_time_s",
    "train_wall_time_s", "train_wall_time_per_seed_s", "random_wall_time_s", "source",
    "planner_rewards", "random_rewards",
)


def _random_seed(seed: int, k: int) -> int:
    # train() seeds its episodes with (seed * 1_000_003 + iteration * 7919) mod (2^31 - 1),
    # which stays far below 2^31 - 1 - 100_000 for the small seeds used here; these do not.
    return 2**31 - 2 - 1000 * seed - k


def random_episodes(task, horizon: int, seed: int, n: int, cache: Path) -> tuple[list[float], float]:
    """Rewards of ``n`` uniformly random episodes of ``horizon`` steps (cached in ``cache``)."""
    key = f"seed{seed}_h{horizon}"
    stored = read_json(cache, what="random-episode cache", default={})
    if key in stored and len(stored[key]["rewards"]) >= n:
        return stored[key]["rewards"][:n], stored[key]["wall_time"]
    t0 = time.perf_counter()
    rewards = []
    env = make_env(task)
    for k in range(n):
        s = _random_seed(seed, k)
        env.set_seed(s)
        torch.manual_seed(s)  # the spec's rand() draws from torch's global generator
        td = env.rollout(horizon)
        if td.numel() != horizon:
            raise RuntimeError(f"{task.name}: random episode ended after {td.numel()} < {horizon} steps")
        rewards.append(float(td["next", "reward"].sum()))
    env.close()
    wall = time.perf_counter() - t0
    stored[key] = {"rewards": rewards, "wall_time": wall}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(stored, indent=1))
    return rewards, wall


def summarise(task_name, per_seed: dict, random_rewards: list[float], *, episodes, steps, overrides,
              train_wall, random_wall, source) -> dict:
    mean = statistics.fmean(random_rewards)
    std = statistics.stdev(random_rewards) if len(random_rewards) > 1 else 0.0
    threshold = max(mean + STD_MARGIN * std, max(random_rewards))
    rewards = {s: [r["episode_reward"] for r in rows] for s, rows in per_seed.items()}
    best = {s: max(r[1:]) for s, r in rewards.items()}
    first = {s: next((r for r in rows[1:] if r["episode_reward"] > threshold), None)
             for s, rows in per_seed.items()}
    return {
        "task": task_name,
        "seeds": " ".join(str(s) for s in per_seed),
        "planner_episodes": episodes,
        "steps_per_episode": steps,
        "overrides": " ".join(f"{k}={v}" for k, v in overrides.items()),
        "random_n": len(random_rewards),
        "random_mean": mean,
        "random_std": std,
        "random_max": max(random_rewards),
        "random_threshold": threshold,
        "best_planner": max(best.values()),
        "worst_seed_best_planner": min(best.values()),
        "last_planner_mean": statistics.fmean(r[-1] for r in rewards.values()),
        "beats_random": all(b > threshold for b in best.values()),
        "first_beating_episode": " ".join(str(f["iteration"]) if f else "never" for f in first.values()),
        "first_beating_wall_time_s": " ".join(f"{f['wall_time']:.0f}" if f else "-" for f in first.values()),
        "train_wall_time_s": train_wall,
        "train_wall_time_per_seed_s": train_wall / len(per_seed),
        "random_wall_time_s": random_wall,
        "source": source,
        "planner_rewards": " | ".join(" ".join(f"{x:.2f}" for x in r[1:]) for r in rewards.values()),
        "random_rewards": " ".join(f"{x:.2f}" for x in random_rewards),
    }


def _parse_overrides(items: list[str]) -> dict[str, dict]:
    """``["pets_reacher:epochs=10", "pets_pusher:population=200,elites=20"]`` -> preset overrides per task."""
    by_task: dict[str, list[str]] = {}
    for item in items:
        task, colon, assignment = item.partition(":")
        if not (task and colon and "=" in assignment):
            raise ValueError(f"--set wants TASK:FIELD=VALUE, got {item!r}")
        by_task.setdefault(task, []).append(assignment)
    return {task: parse_overrides(a, PRESET_FIELDS, what=f"--set {task}") for task, a in by_task.items()}


def cartpole_from_learning_run(path: Path, n_random: int, runs: Path):
    """The ``pets_cartpole`` row from ``benchmarks/learning_cartpole.py``'s csv, with a fresh random baseline."""
    per_seed: dict[int, list[dict]] = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            per_seed.setdefault(int(r["seed"]), []).append(
                {"iteration": int(r["iteration"]), "episode_reward": float(r["episode_reward"]),
                 "wall_time": float(r["wall_time"])})
    task = get_task("pets_cartpole")
    horizon = task.preset("cpu").task_horizon
    rand, rand_wall = [], 0.0
    for seed, rows in per_seed.items():
        extra, wall = random_episodes(task, horizon, seed, n_random, runs / "pets_cartpole" / "random.json")
        rand += [rows[0]["episode_reward"], *extra]
        rand_wall += wall
    rewards = {s: [r["episode_reward"] for r in rows] for s, rows in per_seed.items()}
    episodes = min(len(r) for r in rewards.values()) - 1
    summary = summarise("pets_cartpole", per_seed, rand, episodes=episodes, steps=horizon, overrides={},
                        train_wall=sum(rows[-1]["wall_time"] for rows in per_seed.values()),
                        random_wall=rand_wall, source=f"{path} (benchmarks/learning_cartpole.py, not rerun)")
    return summary, rewards


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    n = len(results)
    cols = min(n, 2)
    rows_ = math.ceil(n / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(5.5 * cols, 3.8 * rows_), squeeze=False)
    for ax, (task, (summary, rewards)) in zip(axes.flat, results.items()):
        m, s = summary["random_mean"], summary["random_std"]
        ax.axhspan(m - s, m + s, color="gray", alpha=0.25, label="random mean ± std")
        ax.axhline(m, color="gray", lw=1)
        ax.axhline(summary["random_threshold"], color="red", ls="--", lw=1,
                   label="beat-random threshold")
        rand = [float(x) for x in summary["random_rewards"].split()]
        ax.plot([0] * len(rand), rand, "x", color="gray", ms=4, label="random episodes")
        for seed, r in rewards.items():
            ax.plot(range(len(r)), r, marker="o", ms=3, label=f"PETS seed {seed}")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(f"{task} ({summary['planner_episodes']} x {summary['steps_per_episode']} steps)")
        ax.set_xlabel("episode (0 = random)")
        ax.set_ylabel("episode reward")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle("PETS, cpu preset, short budget, against a random policy")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(results: dict, command: str) -> str:
    lines = [
        "# PETS against a random policy within a short budget",
        "",
        "Generated by `benchmarks/tasks.py`:",
        "",
        "```",
        command,
        "```",
        "",
        f"`cpu` preset of each task, one thread (`torch.set_num_threads(1)`), {platform.machine()}, "
        f"torch {torch.__version__}. Budget = planner episodes x steps per episode, after the one "
        "random episode that `train()` collects first. Random = episode 0 of every seed plus "
        "extra uniformly random episodes under unused seeds. *Beats random* = best planner episode "
        f"> max(random mean + {STD_MARGIN:g} std, best random episode), for every seed. Wall time = "
        "`train()`'s own clock (model fitting, planning, env, logging and checkpoints), "
        "per seed (mean over seeds); the machine was shared with other jobs, so expect it to be "
        "1.5-2x the unloaded time. *First above* = first planner episode above the threshold "
        "and `train()`'s wall time at its end, per seed.",
        "",
        "| task | budget (planner episodes x steps) | seeds | random mean ± std (n) | random max | best planner reward | beats random? | first above (wall s) | wall time per seed [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for task, (s, _) in results.items():
        budget = f"{s['planner_episodes']} x {s['steps_per_episode']}"
        if s["overrides"]:
            budget += f" ({s['overrides']})"
        best = f"{s['best_planner']:.1f}"
        if len(s["seeds"].split()) > 1:
            best += f" (worst seed {s['worst_seed_best_planner']:.1f})"
        lines.append(
            f"| `{task}` | {budget} | {s['seeds']} | {s['random_mean']:.1f} ± {s['random_std']:.1f} "
            f"({s['random_n']}) | {s['random_max']:.1f} | {best} | "
            f"{'yes' if s['beats_random'] else 'no'} (threshold {s['random_threshold']:.1f}) | "
            f"{s['first_beating_episode']} ({s['first_beating_wall_time_s']}) | "
            f"{s['train_wall_time_per_seed_s']:.0f} |")
    trained = [s for s, _ in results.values() if "not rerun" not in s["source"]]
    lines += ["", f"Total `train()` wall time of the tasks trained here: "
              f"{sum(s['train_wall_time_s'] for s in trained):.0f} s "
              f"(+ {sum(s['random_wall_time_s'] for s in trained):.0f} s of extra random episodes)."]
    if "--resume" in command.split():
        lines += ["", "`--resume` continued each run from its checkpoint under `runs/` (completed runs "
                  "are read back, shorter ones extended); `train()` resumes exactly (episode seeds "
                  "from `(seed, iteration)`, model, optimiser and buffer restored; "
                  "`tests/test_training.py::test_resume_repeats_uninterrupted_run`), so the rows are "
                  "those of an uninterrupted run and the wall times add up the pieces."]
    lines += ["", "Reward of every planner episode (episodes 1..N; seeds separated by `|`):", "",
              "| task | planner episodes | source |", "|---|---|---|"]
    for task, (s, _) in results.items():
        lines.append(f"| `{task}` | {s['planner_rewards']} | {s['source']} |")
    lines += ["", "![rewards](tasks_benchmark.png)", ""]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags (``--seeds`` a list, ``--set TASK:FIELD=VALUE ...``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--episodes", nargs="+", default=[],
                   help="planner episodes: one int for every task, or TASK=N pairs "
                        f"(defaults {EPISODES})")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED", help="seeds, a list (default: 0)")
    p.add_argument("--random-episodes", type=int, default=10,
                   help="extra random episodes per seed for the random baseline")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="TASK:FIELD=VALUE", dest="sets",
                   help="preset fields to replace for one task, e.g. pets_halfcheetah:task_horizon=300; "
                        f"fields: {', '.join(PRESET_FIELDS)}")
    p.add_argument("--cartpole-csv", default=CARTPOLE_CSV,
                   help="learning_cartpole.py's csv to include pets_cartpole from ('' to skip)")
    p.add_argument("--runs", default="runs/tasks_benchmark")
    p.add_argument("--out", default="docs/results")
    p.add_argument("--resume", action="store_true", help="continue each run from its checkpoint")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    try:
        overrides = _parse_overrides(args.sets)
    except ValueError as err:
        p.error(str(err))
    torch.set_num_threads(1)
    command = "python benchmarks/tasks.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))

    episodes = dict(EPISODES)
    for e in sorted(args.episodes, key=lambda e: "=" in e):  # a plain N first, then TASK=N pairs
        if "=" in e:
            t, n = e.split("=")
            episodes[t] = int(n)
        else:
            episodes = {t: int(e) for t in args.tasks}
    runs, out = Path(args.runs), Path(args.out)

    results: dict = {}
    for task_name in args.tasks:
        task = get_task(task_name)
        n_ep = episodes.get(task_name, task.preset("cpu").online_episodes)
        ov = overrides.get(task_name, {})
        horizon = task.preset("cpu").replace(**ov).task_horizon
        per_seed, rand, train_wall, rand_wall = {}, [], 0.0, 0.0
        for seed in args.seeds:
            t0 = time.perf_counter()
            res = train(task, "cpu", episodes=n_ep, seed=seed, out_dir=runs / task_name / f"seed{seed}",
                        resume=args.resume, logger="csv", progress=not args.no_progress, **ov)
            rows = res.rows[: n_ep + 1]
            per_seed[seed] = rows
            r = [row["episode_reward"] for row in rows]
            train_wall += rows[-1]["wall_time"]
            extra, wall = random_episodes(task, horizon, seed, args.random_episodes,
                                          runs / task_name / "random.json")
            rand += [r[0], *extra]
            rand_wall += wall
            print(f"{task_name} seed {seed}: planner {[round(x, 1) for x in r[1:]]}, "
                  f"random {statistics.fmean([r[0], *extra]):.1f}, "
                  f"train wall {rows[-1]['wall_time']:.0f} s ({time.perf_counter() - t0:.0f} s this call)",
                  flush=True)
        summary = summarise(task_name, per_seed, rand, episodes=n_ep, steps=horizon, overrides=ov,
                            train_wall=train_wall, random_wall=rand_wall, source=str(runs / task_name))
        results[task_name] = (summary, {s: [row["episode_reward"] for row in rows] for s, rows in per_seed.items()})
        print(f"{task_name}: best planner {summary['best_planner']:.1f} vs random "
              f"{summary['random_mean']:.1f} ± {summary['random_std']:.1f} (max {summary['random_max']:.1f}) "
              f"-> beats random: {summary['beats_random']}", flush=True)

    if args.cartpole_csv and Path(args.cartpole_csv).exists() and "pets_cartpole" not in results:
        results = {"pets_cartpole": cartpole_from_learning_run(Path(args.cartpole_csv), args.random_episodes, runs),
                   **results}

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "tasks_benchmark.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(SUMMARY_FIELDS))
        w.writeheader()
        for s, _ in results.values():
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in s.items()})
    plot(results, out / "tasks_benchmark.png")
    md = markdown(results, command)
    (out / "tasks_benchmark.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
