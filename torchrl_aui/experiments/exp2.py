"""Experiment II as library calls: online training from scratch while the gates skip replanning, and its report.

:func:`run_exp2` trains one run per (gate spec, seed), each a
:func:`~torchrl_aui.training.train` call with that gate (the run
``examples/train.py`` makes), through a
:class:`~torchrl_aui.experiments.SweepRunner`. A run lives in
``<out>/<gate label>/seed<k>/``; it checkpoints after every episode and
resumes from there, and the runner logs each finished run to
``<out>/runs.jsonl``, so a rerun skips the finished runs and continues the
interrupted ones mid-run; in stages (``stage``) the runs advance level, a
few episodes each at a time. :func:`exp2_report` reads the runs' ``metrics.csv``
back and writes the table (beside the paper's numbers,
:mod:`~torchrl_aui.experiments.paper_online`) and the figure; it refuses an
incomplete set of runs and names what is missing.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..analysis import EXP2_COLUMNS, MissingRunsError, exp2_row, paired_episodes
from ..io import NUMBER, FolderLock, LoadError, read_json
from ..tasks import get_task
from ..viz.style import new_figure, save_figure
from ..viz.tables import markdown_table
from ..training import train
from .options import PRESET_FIELDS, check_gate_specs, check_seeds, device_field
from .paper_online import PAPER_ONLINE_COLUMNS, paper_online_row
from .sweep import SweepRunner

__all__ = ["DEFAULT_GATES", "RUNS_KEY", "RUNS_SCHEMA", "EXP2_REPORT_COLUMNS", "Exp2Result", "Exp2Report", "run_exp2",
           "stage_targets", "exp2_job", "read_runs", "read_metrics", "exp2_table", "exp2_markdown", "plot_exp2",
           "exp2_report"]

DEFAULT_GATES = ("baseline", "nskip:n=3", "nskip:n=4", "fut:beta=4,lookahead=1", "bicho:beta=8,lookahead=10")
"""The gates of the paper's Cartpole block (``baseline`` is PETS)."""

RUNS_SCHEMA = {"gate": str, "seed": int, "episodes": int, "label": str, "best": NUMBER, "replan_rate": NUMBER,
               "wall": NUMBER}
"""The fields (and types) every record of ``runs.jsonl`` must hold."""

RUNS_KEY = ("gate", "seed", "episodes")
"""What identifies a run in ``runs.jsonl``: a rerun with more episodes continues every run from its checkpoint."""

EXP2_REPORT_COLUMNS = ("Method", *EXP2_COLUMNS, "plan vs baseline", "compute vs baseline", "FLOPs per episode",
                       "FLOPs vs baseline", "Rw / baseline", "Rw 2nd half", "Δ 2nd half", "Δ CI low", "Δ CI high",
                       *PAPER_ONLINE_COLUMNS)
"""The columns of the report's table. ``Rw 2nd half``: the mean reward of the second half of the planner
episodes; ``Δ 2nd half`` and its 95 % interval: its difference from the baseline's, paired by seed and
episode (:func:`~torchrl_aui.analysis.paired_episodes`)."""

_SETTING = ("task", "preset", "overrides")


@dataclass
class Exp2Result:
    """What :func:`run_exp2` returns.

    Attributes:
        out: the folder of the runs, ``experiment.json`` and ``runs.jsonl``.
        experiment: the content of ``experiment.json``: ``task``, ``preset``,
            ``episodes``, ``seeds``, ``methods`` (``{label: spec}``) and ``overrides``.
        records: one per (gate, seed), in that order: the job's fields,
            ``best`` (the best planner episode's reward), ``replan_rate``
            (over the planner episodes), ``wall`` (seconds of all iterations)
            and ``job_key``.
    """

    out: Path
    experiment: dict
    records: list[dict]

    def report(self, out: str | os.PathLike | None = None, *, baseline: str = "Baseline",
               keep_runs: bool = False) -> "Exp2Report":
        """:func:`exp2_report` of these runs."""
        return exp2_report(self.out, out, baseline=baseline, keep_runs=keep_runs)


def exp2_job(job: Mapping[str, Any]) -> dict:
    """Trains (or resumes, or reads back) one Experiment II run; the job function of :func:`run_exp2`.

    Args:
        job: ``task``, ``preset`` (names), ``episodes``, ``seed``, ``gate``
            (spec), ``out_dir``; optional ``overrides`` (preset fields; lists
            become tuples), ``device`` (default ``"cpu"``) and further
            fields, copied to the record.

    Returns:
        The job's fields with ``best``, ``replan_rate`` and ``wall`` of its
        first ``episodes`` planner episodes.
    """
    torch.set_num_threads(1)
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in (job.get("overrides") or {}).items()}
    episodes = int(job["episodes"])
    result = train(job["task"], job["preset"], episodes=episodes, seed=int(job["seed"]), out_dir=job["out_dir"],
                   resume=True, gate=job["gate"], logger="csv", progress=False, device=job.get("device", "cpu"),
                   **overrides)
    rows = result.rows[: episodes + 1]
    planned = rows[1:]
    return {**job, "best": max(r["episode_reward"] for r in planned),
            "replan_rate": sum(r["replans"] for r in planned) / sum(r["steps"] for r in planned),
            "wall": sum(r["iteration_time"] for r in rows)}


def _overrides(task: str, preset: str, overrides: Mapping[str, Any] | None) -> dict:
    """The preset overrides as JSON holds them, after checking that the preset takes them."""
    if not isinstance(task, str) or not isinstance(preset, str):
        raise TypeError(f"task and preset must be registry names (change preset fields with overrides), "
                        f"got {task!r} and {preset!r}")
    base = get_task(task).preset(preset)
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(PRESET_FIELDS))
    if unknown:
        raise ValueError(f"overrides: unknown preset field(s) {unknown}; accepted: {', '.join(PRESET_FIELDS)}")
    base.replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})
    return json.loads(json.dumps(overrides))


def _check_same_setting(path: Path, experiment: dict) -> None:
    """Refuses to add runs of another task, preset or overrides to a folder of Experiment II runs."""
    old = read_json(path, what="experiment description", default={})
    if not old:
        return
    differ = [f"{f}: {old.get(f, {} if f == 'overrides' else None)!r} there, {experiment[f]!r} now"
              for f in _SETTING if old.get(f, {} if f == "overrides" else None) != experiment[f]]
    if differ:
        raise ValueError(f"{path.parent} holds Experiment II runs of another setting ({'; '.join(differ)}); "
                         f"use another out folder")


def run_exp2(task: str, gates: Sequence[str], seeds: Sequence[int], *, preset: str = "cpu", episodes: int = 15,
             out: str | os.PathLike, overrides: Mapping[str, Any] | None = None,
             runner: SweepRunner | None = None, device="cpu", stage: int | None = None) -> Exp2Result:
    """Experiment II: one online training run from scratch per (gate spec, seed), resumable.

    Every run is :func:`~torchrl_aui.training.train` with ``resume=True``,
    ``episodes`` planner episodes after the random one, the preset with
    ``overrides``, and the gate; it writes ``metrics.csv``, the csv logger's
    files and ``checkpoint.pt`` to ``<out>/<gate label>/seed<k>/``.
    ``experiment.json`` describes the call for :func:`exp2_report`, with
    the planner episodes of the last stage every run finished.

    With ``stage=k`` the runs advance in stages of ``k`` planner episodes
    (counted from the fewest any run has), every run finishing a stage
    before any starts the next: a call stopped part-way leaves all runs
    within one stage of each other, and the report reads the last stage
    they all finished. Without it, the runs go one after another, each to
    ``episodes``.

    Args:
        task: a registered task name.
        gates: gate specs, e.g. ``["baseline", "nskip:n=3", "fut:beta=4,lookahead=1"]``.
        seeds: a list of run seeds, e.g. ``[0, 1, 2]``.
        preset: the task's preset name.
        episodes: planner episodes per run, at least 1.
        out: the experiment's folder.
        overrides: preset fields to replace, e.g. ``{"epochs": 2}``.
        runner: where the runs go; default one at a time in this process.
            With ``runner.progress`` a line is printed per finished run.
        device: where each run trains and plans (the job field ``"device"``,
            e.g. ``"cuda"``); a run resumes only on the device it started on.
        stage: planner episodes per stage, at least 1; default one stage.

    Returns:
        An :class:`Exp2Result`, of the last stage.

    Raises:
        KeyError: an unknown task, preset or gate name.
        TypeError, ValueError: bad gates, seeds, episodes, stage or overrides (the
            message names the value and what is accepted), or ``out`` holding
            runs of another task, preset or overrides.
        torchrl_aui.experiments.JobError: a run failed; the finished ones stay logged.
    """
    methods, seeds = check_gate_specs(gates), check_seeds(seeds)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if stage is not None and (isinstance(stage, bool) or not isinstance(stage, int) or stage < 1):
        raise ValueError(f"stage must be an integer >= 1 (planner episodes per stage), got {stage!r}")
    experiment = {"task": task, "preset": preset, "episodes": episodes, "seeds": seeds, "methods": methods,
                  "overrides": _overrides(task, preset, overrides)}
    out = Path(out)
    with FolderLock(out, "exp2") as lock:
        return _run_exp2(task, preset, episodes, seeds, methods, experiment, out, runner, device, lock, stage)


def _run_exp2(task: str, preset: str, episodes: int, seeds: list[int], methods: dict, experiment: dict, out: Path,
              runner: SweepRunner | None, device, lock: FolderLock, stage: int | None) -> Exp2Result:
    """:func:`run_exp2` once it holds ``out``; each run's folder is held by its own job."""
    _check_same_setting(out / "experiment.json", experiment)
    dirs = {(label, seed): _run_dir(out, label, seed) for label in methods for seed in seeds}
    done = min(max(len(_run_rows(d)) - 1, 0) for d in dirs.values())
    targets = stage_targets(done, episodes, stage)
    (out / "experiment.json").write_text(json.dumps({**experiment, "episodes": min(done, episodes) or targets[0]},
                                                    indent=2))
    runner = SweepRunner() if runner is None else runner

    def summary(job, r):
        from tqdm.auto import tqdm

        tqdm.write(f"{r['label']} seed {r['seed']}: {r['episodes']} planner episodes, best {r['best']:.1f}, "
                   f"replan {r['replan_rate']:.0%}, {r['wall']:.0f} s")

    desc = f"exp2 runs ({task})"
    for n, target in enumerate(targets, 1):
        jobs = [{"task": task, "preset": preset, "episodes": target, "seed": seed, "gate": methods[label],
                 "label": label, "out_dir": str(path), "overrides": experiment["overrides"], **device_field(device)}
                for (label, seed), path in dirs.items()]
        records = runner.run(exp2_job, jobs, out / "runs.jsonl", key=RUNS_KEY, schema=RUNS_SCHEMA, guard=lock.check,
                             on_result=summary if runner.progress else None,
                             desc=desc if len(targets) == 1 else f"{desc}, stage {n}/{len(targets)}: {target} episodes")
        (out / "experiment.json").write_text(json.dumps({**experiment, "episodes": target}, indent=2))
    return Exp2Result(out, experiment, records)


def stage_targets(done: int, episodes: int, stage: int | None) -> list[int]:
    """The planner episodes each stage of :func:`run_exp2` ends at.

    Args:
        done: planner episodes every run has already.
        episodes: the last stage's end.
        stage: planner episodes per stage; ``None``: one stage.

    Examples:
        >>> stage_targets(7, 20, 3)
        [10, 13, 16, 19, 20]
        >>> stage_targets(0, 5, None), stage_targets(9, 5, 2)
        ([5], [5])
    """
    if stage is None or done >= episodes:
        return [episodes]
    return [*range(done + stage, episodes, stage), episodes]


def _run_rows(run_dir: Path) -> list[dict[str, float]]:
    """A run's ``metrics.csv`` rows (the first is the random episode); none before its first episode."""
    path = run_dir / "metrics.csv"
    return read_metrics(path) if path.exists() else []


# ------------------------------------------------------------------------------- the report

def _run_dir(root: str | os.PathLike, label: str, seed: int) -> Path:
    """The folder of one (gate label, seed) run under an experiment's ``root``: ``root/<label>/seed<seed>``."""
    return Path(root) / label / f"seed{seed}"


def read_runs(root: str | os.PathLike, methods: Sequence[str], seeds: Sequence[int],
              episodes: int) -> dict[str, dict[int, list[dict]]]:
    """The metrics rows of every run, ``{label: {seed: rows}}``: the random and ``episodes`` planner episodes each.

    Raises:
        MissingRunsError: some runs are missing or have fewer episodes; the
            message names every one of them with the episodes it has.
    """
    root = Path(root)
    runs: dict[str, dict[int, list[dict]]] = {}
    missing = []
    for label in methods:
        runs[label] = {}
        for seed in seeds:
            rows = _run_rows(_run_dir(root, label, seed))
            if len(rows) < episodes + 1:
                missing.append(f"{label} seed {seed} ({max(len(rows) - 1, 0)}/{episodes} planner episodes)")
            runs[label][seed] = rows[: episodes + 1]
    if missing:
        raise MissingRunsError("incomplete runs: " + "; ".join(missing))
    return runs


METRICS_NEEDED = ("iteration", "episode_reward", "steps", "replans", "plan_time", "gate_time", "iteration_time")
"""The columns of ``metrics.csv`` the report cannot do without; the others may be missing."""


def read_metrics(path: str | os.PathLike) -> list[dict[str, float]]:
    """The rows of a run's ``metrics.csv`` as numbers.

    Raises:
        torchrl_aui.io.LoadError: a column of :data:`METRICS_NEEDED` is
            missing, or a value is not a number; the message names the file
            and the line.
    """
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in METRICS_NEEDED if c not in (reader.fieldnames or [])]
        if missing:
            raise LoadError(f"run metrics {path}: no column {missing} (it has {reader.fieldnames})")
        rows = []
        for line, row in enumerate(reader, 2):
            try:
                rows.append({k: float(v) for k, v in row.items() if k is not None})
            except (TypeError, ValueError):
                bad = next(k for k, v in row.items() if not _is_number(v))
                raise LoadError(f"run metrics {path}, line {line}: column {bad!r} is not a number: "
                                f"{row[bad]!r}") from None
    return rows


def _is_number(value) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


def _baseline_episode_time(by_seed: Mapping[int, Sequence[Mapping]]) -> float:
    """The mean iteration time of the planner episodes, over the seeds."""
    return float(np.mean([np.mean([r["iteration_time"] for r in rows[1:]]) for rows in by_seed.values()]))


def _plan_time(by_seed: Mapping[int, Sequence[Mapping]]) -> float:
    return float(np.mean([sum(r["plan_time"] + r["gate_time"] for r in rows) for rows in by_seed.values()]))


def _model_rows(by_seed: Mapping[int, Sequence[Mapping]]) -> float:
    """Ensemble forward rows of planning and gating per run: the compute, independent of the machine's load."""
    return float(np.mean([sum(r["plan_model_rows"] + r["gate_model_rows"] for r in rows)
                          for rows in by_seed.values()]))


def _flops_per_episode(by_seed: Mapping[int, Sequence[Mapping]]) -> float | None:
    """Model FLOPs of planning and gating per planner episode, over the seeds (``None`` for runs logged
    before ``metrics.csv`` counted them)."""
    if any("plan_flops" not in rows[0] for rows in by_seed.values()):
        return None
    return float(np.mean([np.mean([r["plan_flops"] + r["gate_flops"] for r in rows[1:]])
                          for rows in by_seed.values()]))


def exp2_table(runs: Mapping[str, Mapping[int, Sequence[Mapping]]], *, task: str,
               baseline: str = "Baseline") -> list[dict]:
    """One row per gate with :data:`EXP2_REPORT_COLUMNS`: the paper's columns and ours, ratios to ``baseline``.

    Our columns are :func:`~torchrl_aui.analysis.exp2_row`'s; the paper's
    come from :func:`~torchrl_aui.experiments.paper_online.paper_online_row`.

    Args:
        runs: :func:`read_runs`'s ``{label: {seed: rows}}``.
        task: the task name, which picks the paper's block.
        baseline: the label the ratios are taken to.

    Raises:
        ValueError: ``baseline`` is not one of the labels.
    """
    if baseline not in runs:
        raise ValueError(f"baseline {baseline!r} is not among the runs' gates {list(runs)}; "
                         f"pass one of them as the baseline")
    base = runs[baseline]
    base_ep, base_plan, base_rows = _baseline_episode_time(base), _plan_time(base), _model_rows(base)
    base_flops = _flops_per_episode(base)
    table = []
    for label, by_seed in runs.items():
        row = {"Method": label, **exp2_row(by_seed, base_ep)}
        row["plan vs baseline"] = row["plan time [s]"] / base_plan
        row["compute vs baseline"] = _model_rows(by_seed) / base_rows
        flops = row["FLOPs per episode"] = _flops_per_episode(by_seed)
        row["FLOPs vs baseline"] = None if flops is None or not base_flops else flops / base_flops
        episodes = min(len(rows) for rows in by_seed.values()) - 1
        late = paired_episodes(by_seed, base, first=episodes // 2 + 1)
        row["Rw 2nd half"], row["Δ 2nd half"] = late["reward_mean"], late["diff_mean"]
        row["Δ CI low"], row["Δ CI high"] = late["diff_ci_low"], late["diff_ci_high"]
        row.update(paper_online_row(task, label))
        table.append(row)
    base_rw = next(r["Rw"] for r in table if r["Method"] == baseline)
    for row in table:
        row["Rw / baseline"] = row["Rw"] / base_rw
    return table


def _fmt(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if abs(value) >= 1e6:
            return f"{value:.3g}"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)


def exp2_markdown(table: Sequence[Mapping], experiment: Mapping, baseline_episode_time: float) -> str:
    """The report's ``table.md``: a line on the setting, then the table of :func:`exp2_table`'s rows."""
    setting = f"{experiment['task']}, preset {experiment['preset']}"
    if experiment.get("overrides"):
        setting += ", " + ", ".join(f"{k}={v}" for k, v in experiment["overrides"].items())
    lines = [f"{setting}, {experiment['episodes']} planner episodes, seeds {experiment['seeds']}; "
             f"baseline mean iteration time {baseline_episode_time:.1f} s", ""]
    return "\n".join(lines) + "\n" + markdown_table(EXP2_REPORT_COLUMNS, ([r[c] for c in EXP2_REPORT_COLUMNS]
                                                                          for r in table), _fmt)


def plot_exp2(runs: Mapping[str, Mapping[int, Sequence[Mapping]]], baseline_episode_time: float,
              path: str | os.PathLike, experiment: Mapping) -> Path:
    """The report's figure: reward against relative wall time; the second half's rewards by episode (every method
    meets the same goals at the same episode); replanning rate and prediction error by episode."""
    fig = new_figure((7, 13))
    axes = fig.subplots(4, 1, sharex=False)
    for label, by_seed in runs.items():
        rew = np.array([[r["episode_reward"] for r in rows] for rows in by_seed.values()])
        t = np.array([np.cumsum([r["iteration_time"] for r in rows]) for rows in by_seed.values()])
        t = t / baseline_episode_time
        rate = np.array([[r["replan_rate"] for r in rows] for rows in by_seed.values()])
        err = np.array([[r["pred_error"] for r in rows] for rows in by_seed.values()])
        x = t.mean(0)
        (line,) = axes[0].plot(x, rew.mean(0), marker="o", ms=3, label=label)
        axes[0].fill_between(x, rew.min(0), rew.max(0), color=line.get_color(), alpha=0.15)
        axes[0].axvline(x[-1], color=line.get_color(), ls=":", lw=1)
        ep = np.arange(rew.shape[1])
        late = ep >= (rew.shape[1] - 1) // 2 + 1
        axes[1].plot(ep[late], rew.mean(0)[late], marker="o", ms=3, label=label)
        axes[2].plot(ep[1:], rate.mean(0)[1:] * 100, marker="o", ms=3, label=label)
        axes[3].plot(ep[1:], err[:, 1:].mean(0), marker="o", ms=3, label=label)
    axes[0].set_xlabel("relative wall time [baseline episodes]")
    axes[0].set_ylabel("episode reward (mean, min-max band)")
    axes[1].set_xlabel("episode (second half)")
    axes[1].set_ylabel("episode reward (mean over seeds)")
    axes[2].set_xlabel("episode")
    axes[2].set_ylabel("replanning rate [%]")
    axes[3].set_xlabel("episode")
    axes[3].set_ylabel("mean ||s - ŝ|| of executed steps")
    axes[0].set_title(f"Experiment II, {experiment['task']} ({experiment['preset']} preset, "
                      f"{len(experiment['seeds'])} seed{'s' if len(experiment['seeds']) != 1 else ''})")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, path)


@dataclass
class Exp2Report:
    """What :func:`exp2_report` returns.

    Attributes:
        rows: :func:`exp2_table`'s rows, keyed by :data:`EXP2_REPORT_COLUMNS`.
        markdown: the text of ``table.md``.
        out: the folder holding ``table.md``, ``table.csv`` and ``exp2.png``.
    """

    rows: list[dict]
    markdown: str
    out: Path

    @property
    def table_md(self) -> Path:
        return self.out / "table.md"

    @property
    def table_csv(self) -> Path:
        return self.out / "table.csv"

    @property
    def figure(self) -> Path:
        return self.out / "exp2.png"

    def row(self, label: str) -> dict:
        """The row of ``label``; a KeyError lists the labels there are."""
        for r in self.rows:
            if r["Method"] == label:
                return r
        raise KeyError(f"no row {label!r}; rows: {[r['Method'] for r in self.rows]}")


def exp2_report(runs_dir: str | os.PathLike, out: str | os.PathLike | None = None, *,
                baseline: str = "Baseline", keep_runs: bool = False) -> Exp2Report:
    """The table and figure of the Experiment II runs in ``runs_dir`` (as :func:`run_exp2` wrote them).

    Reads ``experiment.json`` and every (gate, seed) run's ``metrics.csv``,
    and writes ``table.md`` (:func:`exp2_markdown`), ``table.csv`` and
    ``exp2.png`` (:func:`plot_exp2`) to ``out`` (default ``<runs_dir>/report``).
    The paper's online numbers stand beside ours on the tasks it ran.

    With ``keep_runs``, ``out/runs`` gets a copy of ``experiment.json`` and of
    each run's ``metrics.csv`` (no checkpoints), so that ``exp2_report(out / "runs")``
    remakes the same report from a few hundred kilobytes, e.g. in a repository.

    Raises:
        torchrl_aui.io.LoadError: no readable ``experiment.json``.
        MissingRunsError: some runs are missing or unfinished (each is named);
            nothing is written.
        ValueError: ``baseline`` is not one of the runs' labels.
    """
    root = Path(runs_dir)
    experiment = read_json(root / "experiment.json", what="experiment description")
    runs = read_runs(root, experiment["methods"], experiment["seeds"], experiment["episodes"])
    table = exp2_table(runs, task=experiment["task"], baseline=baseline)
    base_ep = _baseline_episode_time(runs[baseline])
    out = Path(out) if out is not None else root / "report"
    with FolderLock(out, "report"):
        return _write_report(runs, table, experiment, base_ep, root, out, keep_runs)


def _write_report(runs: dict, table: list[dict], experiment: dict, base_ep: float, root: Path, out: Path,
                  keep_runs: bool) -> "Exp2Report":
    result = Exp2Report(table, exp2_markdown(table, experiment, base_ep), out)
    result.table_md.write_text(result.markdown)
    with open(result.table_csv, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(EXP2_REPORT_COLUMNS))
        writer.writeheader()
        writer.writerows({c: r[c] for c in EXP2_REPORT_COLUMNS} for r in table)
    plot_exp2(runs, base_ep, result.figure, experiment)
    if keep_runs and (out / "runs").resolve() != root.resolve():
        for label, by_seed in runs.items():
            for seed in by_seed:
                dest = _run_dir(out / "runs", label, seed)
                dest.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(_run_dir(root, label, seed) / "metrics.csv", dest / "metrics.csv")
        shutil.copyfile(root / "experiment.json", out / "runs" / "experiment.json")
    return result
