"""The HalfCheetah learning curves of the CPU recipe: reward against episode and against wall time, per seed.

    torchrl-aui train --task pets_halfcheetah --preset icem_cpu --gates spread:budget=0.5 --seeds 0 \\
        --out runs/halfcheetah --resume --keep-checkpoints 25 50 75 100
    python benchmarks/halfcheetah.py --runs runs/halfcheetah --out docs/results/halfcheetah

Reads every ``<runs>/seed<k>/metrics.csv`` (as far as each run has got: the
training resumes where it stopped) and, where it is there, the run's
``checkpoint.pt``, whose buffer holds every real step. Writes
``learning.csv`` (seed, episode, reward, replanning rate, planning FLOPs,
plan / train / episode time, cumulative wall time, the share of the
episode's steps the cheetah spent on its back, the first such step and the
largest turn of its torso ``|rooty|``),
``learning.png`` (reward against episode and against wall time, with a
quarter of the paper's PETS, and the share on its back against episode)
and prints the table of every seed's best episode so far.

With ``--keep`` a ``learning.csv`` written before (e.g. the committed one)
gives the seeds whose runs are not under ``--runs`` any more: their rows are
read back and written again beside the new seeds, so a recipe's seeds
trained on different machines or in different checkouts share one file and
one figure.
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

from torchrl_aui.experiments import read_metrics
from torchrl_aui.tasks.halfcheetah import upside_down
from torchrl_aui.training.checkpoint import buffer_episodes
from torchrl_aui.viz.style import new_figure, save_figure
from torchrl_aui.viz.tables import markdown_table

PAPER_PETS = 12764.0
"""The paper's Experiment I PETS reward on HalfCheetah (its appendix table)."""

COLUMNS = ("seed", "iteration", "episode_reward", "replan_rate", "plan_flops", "plan_time", "train_time",
           "episode_time", "wall_time", "upside_down", "flip_step", "pitch_max")
INT_COLUMNS = ("seed", "iteration", "flip_step")


def read_runs(runs: Path) -> dict[int, list[dict]]:
    """``{seed: metrics rows}`` of every ``seed<k>`` run under ``runs``, with the posture where it has a checkpoint."""
    curves = {}
    for path in sorted(runs.glob("seed*/metrics.csv")):
        rows = read_metrics(path)
        if (path.parent / "checkpoint.pt").exists():
            add_posture(rows, path.parent / "checkpoint.pt")
        curves[int(path.parent.name.removeprefix("seed"))] = rows
    return curves


def read_learning(path: Path) -> dict[int, list[dict]]:
    """``{seed: rows}`` of a ``learning.csv`` this script wrote: numbers as numbers, empty cells left out."""
    curves: dict[int, list[dict]] = {}
    with open(path, newline="") as f:
        for cells in csv.DictReader(f):
            row = {k: int(v) if k in INT_COLUMNS else float(v) for k, v in cells.items() if v not in ("", None)}
            curves.setdefault(row.pop("seed"), []).append(row)
    return curves


def add_posture(rows: list[dict], checkpoint: Path) -> None:
    """Adds ``upside_down`` (share of the steps), ``flip_step`` (the first, or -1) and ``pitch_max`` to each row.

    ``pitch_max`` is the largest ``|rooty|`` of the episode: past pi the cheetah has turned over, past 2 pi it
    has rolled on through a whole turn.

    Rows past the checkpoint's buffer (a checkpoint older than the metrics) are left without them.
    """
    for row, steps in buffer_episodes(checkpoint, rows):
        obs = steps["observation"]
        back = upside_down(obs)
        row["upside_down"] = float(back.float().mean())
        row["flip_step"] = int(back.nonzero()[0, 0]) if bool(back.any()) else -1
        row["pitch_max"] = float(obs[:, 2].abs().max())


def write(curves: dict[int, list[dict]], out: Path) -> str:
    """``learning.csv`` and ``learning.png`` in ``out``; returns the markdown table of the best episodes."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "learning.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(COLUMNS))
        writer.writeheader()
        for seed, rows in curves.items():
            for row in rows:
                writer.writerow({**{k: row.get(k) for k in COLUMNS}, "seed": seed, "iteration": int(row["iteration"])})
    fig = new_figure((16, 4.2))
    by_episode, by_time, posture = fig.subplots(1, 3)
    by_time.sharey(by_episode)
    for seed, rows in curves.items():
        rewards = [r["episode_reward"] for r in rows]
        by_episode.plot([int(r["iteration"]) for r in rows], rewards, marker="o", ms=2, label=f"seed {seed}")
        by_time.plot([r["wall_time"] / 3600 for r in rows], rewards, marker="o", ms=2, label=f"seed {seed}")
        known = [r for r in rows if "upside_down" in r]
        posture.plot([int(r["iteration"]) for r in known], [r["upside_down"] for r in known], marker="o", ms=2,
                     label=f"seed {seed}")
    for ax in (by_episode, by_time):
        ax.axhline(PAPER_PETS / 4, color="gray", ls="--", lw=1, label="a quarter of the paper's PETS (3191)")
        ax.grid(alpha=0.3)
    by_episode.set_xlabel("episode (0 = random; 1000 steps each)")
    by_episode.set_ylabel("episode reward")
    by_time.set_xlabel("wall time [h] (one torch thread, shared CPU)")
    by_episode.legend(fontsize=8)
    by_episode.set_title("PETS HalfCheetah, iCEM 100x3, 50 % Spread budget")
    posture.set_ylim(-0.02, 1.02)
    posture.grid(alpha=0.3)
    posture.set_xlabel("episode")
    posture.set_ylabel("share of the steps on its back")
    posture.set_title("cos(rooty) < 0")
    save_figure(fig, out / "learning.png")
    table = []
    for seed, rows in curves.items():
        planner = rows[1:]
        best = max(planner, key=lambda r: r["episode_reward"]) if planner else None
        table.append([seed, len(planner), f"{best['episode_reward']:.1f}" if best else "",
                      int(best["iteration"]) if best else "",
                      f"{sum(r['replan_rate'] for r in planner) / len(planner):.3f}" if planner else "",
                      f"{rows[-1]['wall_time'] / 3600:.2f}",
                      sum(r.get("upside_down", 0.0) > 0.5 for r in planner)
                      if all("upside_down" in r for r in planner) else ""])
    return markdown_table(["seed", "planner episodes", "best reward", "at episode", "mean replanning rate",
                           "wall time [h]", "episodes mostly on its back"], table)


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="runs/halfcheetah", help="the --out folder of the training runs")
    p.add_argument("--out", default="runs/halfcheetah/report")
    p.add_argument("--keep", default=None, metavar="LEARNING_CSV",
                   help="a learning.csv written before: its seeds that have no run under --runs are kept")
    return p


def main(argv=None) -> str:
    args = build_parser().parse_args(argv)
    curves = read_runs(Path(args.runs))
    if not curves:
        raise SystemExit(f"no seed<k>/metrics.csv under {args.runs}; train first (see this script's docstring)")
    if args.keep is not None:
        kept = read_learning(Path(args.keep))
        curves = dict(sorted({**{s: rows for s, rows in kept.items() if s not in curves}, **curves}.items()))
    table = write(curves, Path(args.out))
    print(table, end="")
    return table


if __name__ == "__main__":
    main()
