"""Does a gate beat the schedule? Gates at calibrated replanning rates against N-Skip at the same rate, paired.

:func:`compare_gates` is the comparison that decides, on a pre-trained
checkpoint (``torchrl-aui compare`` runs it). Three phases, each resumable
(finished work is appended to a jsonl file in ``out`` and skipped when the
call is made again; the jobs run through a :class:`~torchrl_aui.experiments.SweepRunner`,
local processes or Ray):

1. **Calibration** (``calibration.jsonl``). Every gate family (a spec
   without its threshold) gets, for every target rate, the threshold that
   gives that rate on ``calibration_episodes`` episodes of seed
   ``calibration_seed``; no reward is looked at. Either a search per target
   (:func:`~torchrl_aui.experiments.calibrate_threshold`), or with ``grid``
   one run per grid threshold (``grid.jsonl``) and each target's threshold
   chosen from all of them by :func:`~torchrl_aui.gates.calibrate.pooled_threshold`:
   a search stops at the first value within the tolerance, which can lie
   beyond a cliff that the rate does not show (FSA on Cartpole).
2. **Episodes** (``episodes.jsonl``). PETS, N-Skip for every ``nskip`` n,
   each calibrated gate and each ``fixed`` spec (a gate with its threshold
   set, e.g. the paper's rows, or a budgeted gate such as
   ``spread:budget=0.2``, a row of its family's budget curve) on the same
   episodes, one per seed (:func:`~torchrl_aui.experiments.exp1.run_episode`
   of Experiment I: env seed 10000 + seed).
3. **Report.** Every gate row against N-Skip at its own mean replanning
   rate, interpolated between the two N-Skip settings around it, paired by
   seed, with Student's t interval on the mean difference
   (:func:`~torchrl_aui.analysis.paired_vs_nskip`): ``table.csv``
   (:data:`COLUMNS`), ``table.md`` and ``reward_vs_rate.png``.

A folder holds one checkpoint and planner (``config.json``). Every call that
runs jobs appends the stack they ran on (:func:`~torchrl_aui.io.provenance`,
with the number of jobs) to ``provenance.jsonl``. When every job of a call
is already logged, the checkpoint is not opened, so a committed folder's
table can be made again without its model.
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import torch

from ..analysis import paired_vs_nskip
from ..factory import make_planner
from ..gates import GATES, gate_label, make_gate, parse_gate_spec
from ..gates.calibrate import pooled_threshold
from ..io import NUMBER, FolderLock, append_jsonl, provenance, read_json, read_jsonl
from ..tasks import make_env
from ..viz.tables import markdown_table
from ..viz.versus_nskip import plot_versus_nskip
from .calibration import _calibration_spec, calibrate_threshold
from .exp1 import BURN_IN, EPISODE_KEY, EPISODE_SCHEMA, _check_log_burn_in, episode_jobs, run_episode
from .options import check_log_planner, check_planner, check_positive_int, check_rates, check_seeds
from .paper import PAPER
from .pretrained import pretrained, pretrained_gate
from .sweep import SweepRunner, _finished, job_key

__all__ = ["compare_gates", "Comparison", "calibration_job", "COLUMNS", "CALIBRATION_RECORD", "TARGETS", "NSKIP"]

TARGETS = (0.4, 0.3, 0.2, 0.15, 0.1)
"""The default target replanning rates."""

NSKIP = (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 14)
"""The default N-Skip settings: PETS and these make the curve that every gate is compared with."""

CALIBRATION_RECORD = {"family": str, "target": NUMBER, "threshold": NUMBER, "calibration_rate": NUMBER,
                      "episodes": int, "history": list, "spec": str}
"""The fields every record of ``calibration.jsonl`` and ``grid.jsonl`` holds."""

CALIBRATION_KEY = ("family", "target")
GRID_KEY = ("family", "initial")

COLUMNS = ("method", "target_rate", "seeds", "replan_rate", "reward_mean", "reward_std", "nskip_reward_mean",
           "diff_mean", "diff_ci_low", "diff_ci_high", "threshold", "nskip_rates", "label",
           "early_rate", "late_rate", "early_reward", "late_reward", "wins")
"""The columns of ``table.csv``: one row per gate setting, ``early_*``/``late_*`` before and after ``phase_split``."""


@dataclass
class Comparison:
    """What :func:`compare_gates` returns.

    Attributes:
        rows: one dict per table row (:data:`COLUMNS`): PETS, then each
            family's calibrated targets, then the ``fixed`` specs.
        calibrations: the calibration record of every (family, target) compared.
        out: the folder holding the logs, ``table.csv``, ``table.md`` and ``reward_vs_rate.png``.
    """

    rows: list[dict]
    calibrations: list[dict] = field(default_factory=list)
    out: Path | None = None

    def markdown(self) -> str:
        """The table of ``table.md``."""
        return (self.out / "table.md").read_text() if self.out else ""

    def row(self, label: str) -> dict:
        """The row of a gate label (``SPREAD0.065``, ``Baseline``); a KeyError lists the labels there are."""
        for r in self.rows:
            if r["label"] == label:
                return r
        raise KeyError(f"no row {label!r}; there are {[r['label'] for r in self.rows]}")


def with_threshold(family: str, value) -> str:
    """``family`` (a spec without its threshold) with the threshold set: a full gate spec.

    Examples:
        >>> with_threshold("fut:lookahead=1", 4)
        'fut:beta=4,lookahead=1'
    """
    name, params = parse_gate_spec(family)
    params = {GATES[name].threshold_name: value, **params}
    return name + ":" + ",".join(f"{k}={v}" for k, v in params.items())


def calibration_job(job: Mapping[str, Any]) -> dict:
    """One (family, target) threshold search on the checkpoint; the job function of the calibration phase.

    Args:
        job: ``checkpoint``, ``family`` (a spec without its threshold),
            ``target``, ``planner`` (overrides), ``episodes`` per search run,
            ``iterations`` (search runs at most; 1 runs ``initial`` alone, a
            grid point), ``seed`` of the episodes, ``initial`` (the first
            threshold; ``None``: the gate class's ``initial_threshold``) and ``tol``.

    Returns:
        ``family``, ``target``, ``threshold`` (4 significant digits),
        ``calibration_rate``, ``episodes``, ``initial``, ``history``
        (``[threshold, rate]`` per run) and ``spec`` (the family at that threshold).
    """
    torch.set_num_threads(1)
    loaded = pretrained(job["checkpoint"])
    preset = loaded.preset.replace(**check_planner(job.get("planner")))
    planner = make_planner(loaded.task, loaded.model, preset)
    name, params = parse_gate_spec(job["family"])
    cls = GATES[name]
    initial = cls.initial_threshold if job.get("initial") is None else job["initial"]

    def factory(value):
        return pretrained_gate((name, {**params, cls.threshold_name: value}), job["checkpoint"])

    res = calibrate_threshold(make_env(loaded.task), planner, factory, job["target"], initial=initial,
                              steps=preset.task_horizon, episodes=job["episodes"], iterations=job["iterations"],
                              tol=job["tol"], seed=job["seed"])
    value = float(f"{res.threshold:.4g}")
    return {"family": job["family"], "target": job["target"], "threshold": value, "calibration_rate": res.rate,
            "episodes": job["episodes"], "initial": job.get("initial"), "history": res.history,
            "spec": with_threshold(job["family"], value)}


def _phases(episodes: Sequence[Mapping], split: int) -> dict:
    """Replanning rate and reward per step before and after step ``split``, over the episodes."""
    out = {}
    for name, part in (("early", slice(0, split)), ("late", slice(split, None))):
        flags = [c == "1" for e in episodes for c in e["replanned"][part]]
        rewards = [w for e in episodes for w in e.get("rewards", [])[part]]
        out[f"{name}_rate"] = sum(flags) / len(flags) if flags else float("nan")
        out[f"{name}_reward"] = sum(rewards) / len(rewards) if rewards else float("nan")
    return out


def _check_family(family: str, value) -> None:
    """Fails early on a bad family: unknown gate, no threshold, the threshold set, or a bad option."""
    name, params = _calibration_spec(family)
    make_gate(with_threshold(family, GATES[name].initial_threshold if value is None else value))


def _read_initial(path) -> dict:
    """The open-loop thresholds of ``benchmarks/gate_readings.py``'s ``beta_for_rate.csv``: ``{(family, target): value}``."""
    guesses = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                if key.startswith("beta_") and value not in ("", "nan"):
                    guesses[row["reading"], float(key[5:])] = float(value)
    return guesses


def compare_gates(checkpoint: str | os.PathLike, gates: Sequence[str] = (), *, out: str | os.PathLike,
                  targets: Sequence[float] = TARGETS, fixed: Sequence[str] = (), nskip: Sequence[int] = NSKIP,
                  seeds: Iterable[int] = range(10), planner: Mapping[str, Any] | None = None,
                  grid: Sequence[float] = (), grid_gates: Sequence[str] | None = None,
                  calibration_episodes: int = 4, calibration_iterations: int = 5, calibration_seed: int = 0,
                  tolerance: float = 0.02, initial: float | None = None, initial_from: str | os.PathLike | None = None,
                  phase_split: int = 50, burn_in: int = BURN_IN, runner: SweepRunner | None = None) -> Comparison:
    """Compares gates at calibrated replanning rates with N-Skip at the same rate, on paired seeds.

    Args:
        checkpoint: a checkpoint written by :func:`~torchrl_aui.training.train`.
        gates: gate families, specs without their threshold (``spread``,
            ``fut:lookahead=1``); a gate registered by your own module works
            once that module is imported (``runner.imports``).
        out: the folder of the logs, the table and the figure.
        targets: the replanning rates every family is calibrated to.
        fixed: full gate specs run as they are: a threshold set (the paper's
            rows), or a budget (``spread:budget=0.2``).
        nskip: the N-Skip settings whose curve, with PETS, every row is compared with.
        seeds: episode seeds (env seed 10000 + seed), the same for every row.
        planner: overrides of the checkpoint preset's planner fields, e.g.
            ``{"population": 200}`` or ``{"planner": "icem"}``.
        grid: thresholds each grid family runs once at; a target's threshold
            is then chosen from all of them (:func:`~torchrl_aui.gates.calibrate.pooled_threshold`).
        grid_gates: the families the grid calibrates (default: every one
            when ``grid`` is given); the others are searched per target.
        calibration_episodes: episodes per calibration run.
        calibration_iterations: search runs at most, per (family, target).
        calibration_seed: the seed of the calibration episodes.
        tolerance: a search stops this close to its target.
        initial: the first threshold of every search (``None``: the gate's
            ``initial_threshold``).
        initial_from: a ``beta_for_rate.csv`` of ``benchmarks/gate_readings.py``
            whose open-loop threshold for a family and target, where it has
            one, is the first one tried.
        phase_split: the table's rate and reward before / after this step.
        burn_in: unscored episodes a gate that learns online (a budget) runs before each scored one.
        runner: where the jobs run (default: one at a time in this process).

    Returns:
        The :class:`Comparison`; its table is also in ``out``.

    Raises:
        KeyError: an unknown gate.
        TypeError, ValueError: bad specs, rates, seeds or planner fields; a
            grid family that is not among ``gates``; a folder that holds
            another checkpoint or planner.
        FileNotFoundError: the checkpoint is missing and some job has not run yet.
        torchrl_aui.experiments.JobError: a job failed; the finished ones stay logged.

    Example:
        Spread and FUT on a Cartpole model, five targets each, on ten paired
        seeds, two jobs at a time (``torchrl-aui compare`` with the same flags)::

            from torchrl_aui.experiments import SweepRunner, compare_gates

            result = compare_gates("runs/pets_cartpole/seed0/checkpoint.pt", ["spread", "fut:lookahead=1"],
                                   out="runs/compare_cartpole", planner={"population": 200, "particles": 10},
                                   runner=SweepRunner(workers=2, progress=True))
            print(result.markdown())
    """
    runner = SweepRunner() if runner is None else runner
    gates, fixed = list(dict.fromkeys(gates)), list(dict.fromkeys(fixed))
    grid = list(grid)
    grid_gates = list(grid_gates) if grid_gates else (list(gates) if grid else [])
    if set(grid_gates) - set(gates):
        raise ValueError(f"grid_gates {sorted(set(grid_gates) - set(gates))} are not among the gates {gates}")
    if grid_gates and not grid:
        raise ValueError("grid_gates need grid thresholds")
    for family in gates:
        _check_family(family, grid[0] if family in grid_gates else initial)
    for spec in fixed:
        make_gate(spec)
    targets = check_rates(targets)
    seeds = check_seeds(seeds)
    nskip_specs = [f"nskip:n={check_positive_int('an N-Skip setting (nskip)', n)}" for n in nskip]
    planner = check_planner(planner)
    out = Path(out)
    with FolderLock(out, "compare") as lock:
        config = _check_config(out, str(checkpoint), planner)
        setup = _Setup(str(checkpoint), planner, runner, out, lock.check)
        guesses = _read_initial(initial_from) if initial_from else {}
        settings = {"episodes": calibration_episodes, "seed": calibration_seed, "tol": tolerance}
        calibrations = _calibrate(setup, gates, grid, grid_gates, targets, settings, calibration_iterations,
                                  initial, guesses)
        wanted = [c["spec"] for c in calibrations]
        specs = list(dict.fromkeys(["baseline", *nskip_specs, *wanted, *fixed]))
        log = out / "episodes.jsonl"
        check_log_planner(log, planner)
        _check_log_burn_in(log, burn_in)
        jobs = episode_jobs(checkpoint, specs, seeds, planner, burn_in=burn_in)
        setup.need_checkpoint(jobs, log, EPISODE_KEY, EPISODE_SCHEMA)
        episodes = runner.run(run_episode, jobs, log, key=EPISODE_KEY, schema=EPISODE_SCHEMA,
                              desc="episodes", guard=lock.check, on_result=setup.count)
        if setup.ran:
            append_jsonl(out / "provenance.jsonl", {"jobs": setup.ran, **provenance()})
        task = config.get("task") or _task_name(setup)
        rows = _report(out, calibrations, episodes, fixed, nskip_specs, task, phase_split)
    return Comparison(rows, calibrations, out)


@dataclass
class _Setup:
    checkpoint: str
    planner: dict
    runner: SweepRunner
    out: Path
    guard: Any
    loaded: bool = False
    ran: int = 0

    def count(self, job, record) -> None:
        self.ran += 1

    def need_checkpoint(self, jobs, log, key, schema) -> None:
        """Raises FileNotFoundError when some job is not in ``log`` and the checkpoint is missing."""
        if self.loaded:
            return
        done = _finished(log, key, schema)
        if all(job_key(j, key) in done for j in jobs):
            return
        if not os.path.exists(self.checkpoint):
            raise FileNotFoundError(f"checkpoint {self.checkpoint} not found, and {self.out} lacks some of the "
                                    f"jobs; train it first (torchrl-aui train), or pass the right path")
        pretrained(self.checkpoint).preset.replace(**self.planner)
        self.loaded = True

    def run(self, fn, jobs, log, key, desc) -> list[dict]:
        if not jobs:
            return []
        self.need_checkpoint(jobs, log, key, CALIBRATION_RECORD)
        return self.runner.run(fn, jobs, log, key=key, schema=CALIBRATION_RECORD, desc=desc, guard=self.guard,
                               on_result=self.count)


def _check_config(out: Path, checkpoint: str, planner: dict) -> dict:
    """The folder's ``config.json``, written on first use; refuses another checkpoint or planner."""
    path = out / "config.json"
    config = {"checkpoint": checkpoint, "planner": planner}
    if path.exists():
        held = read_json(path, what="comparison config")
        if {k: held.get(k) for k in config} != config:
            raise ValueError(f"{out} holds a comparison of {json.dumps({k: held.get(k) for k in config})}, "
                             f"not of {json.dumps(config)}; use another out folder")
        return held
    if os.path.exists(checkpoint):
        config["task"] = pretrained(checkpoint).task.name
    path.write_text(json.dumps(config))
    return config


def _task_name(setup: _Setup) -> str | None:
    return pretrained(setup.checkpoint).task.name if os.path.exists(setup.checkpoint) else None


def _calibrate(setup: _Setup, gates, grid, grid_gates, targets, settings, iterations, initial, guesses) -> list[dict]:
    """The calibration record of every (family, target), from the logs or run now, in table order."""
    base = {"checkpoint": setup.checkpoint, "planner": setup.planner, **settings}
    cal_log = setup.out / "calibration.jsonl"
    if grid_gates:
        jobs = [{**base, "family": fam, "target": 0.5, "iterations": 1, "initial": value}
                for fam in grid_gates for value in grid]
        measured = setup.run(calibration_job, jobs, setup.out / "grid.jsonl", GRID_KEY, "grid")
        done = {(c["family"], c["target"]) for c in read_jsonl(cal_log, what="calibration log",
                                                                 schema=CALIBRATION_RECORD)}
        for fam in grid_gates:
            points = sorted(tuple(g["history"][0]) for g in measured if g["family"] == fam)
            for target in targets:
                if (fam, target) in done:
                    continue
                value, rate = pooled_threshold(points, target)
                append_jsonl(cal_log, {"family": fam, "target": target, "threshold": value, "calibration_rate": rate,
                                       "episodes": settings["episodes"], "initial": None, "history": points,
                                       "spec": with_threshold(fam, value), "rule": "grid, pooled_threshold"})
    jobs = [{**base, "family": fam, "target": t, "iterations": iterations, "initial": guesses.get((fam, t), initial)}
            for fam in gates for t in targets]
    searched = [j for j in jobs if j["family"] not in grid_gates]
    by_key = {job_key(r, CALIBRATION_KEY): r for r in setup.run(calibration_job, searched, cal_log,
                                                                  CALIBRATION_KEY, "calibration")}
    for key, record in _finished(cal_log, CALIBRATION_KEY, CALIBRATION_RECORD).items():
        by_key.setdefault(key, record)
    return [by_key[job_key(j, CALIBRATION_KEY)] for j in sorted(jobs, key=lambda j: (j["family"], -j["target"]))]


def _report(out: Path, calibrations, episodes, fixed, nskip_specs, task, split) -> list[dict]:
    """``table.csv``, ``table.md`` and ``reward_vs_rate.png`` from the episodes; returns the rows."""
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
                     "wins": f"{sum(d > 0 for d in cmp['diffs'])}/{len(cmp['diffs'])}", **_phases(eps, split)})

    row("baseline", 1.0, "baseline", "")
    for c in calibrations:
        row(c["family"], c["target"], c["spec"], c["threshold"])
    for spec in fixed:
        name, params = parse_gate_spec(spec)
        if "budget" in params:
            family = ",".join([name, *(f"{k}={v}" for k, v in params.items() if k != "budget")])
            row(family.replace(",", ":", 1) + " (budget)", params["budget"], spec, "")
        else:
            row(spec + " (fixed)", "", spec, params.get(GATES[name].threshold_name, ""))
    with open(out / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    (out / "table.md").write_text(_markdown(rows, split))
    curve = []
    for spec in ["baseline", *nskip_specs]:
        eps = by_spec.get(spec)
        if eps:
            rewards = torch.tensor([e["reward"] for e in eps], dtype=torch.float64)
            curve.append((sum(e["replans"] / e["steps"] for e in eps) / len(eps), float(rewards.mean()),
                          float(rewards.std(unbiased=False))))
    paper = PAPER.get(task, {}) if task else {}
    paper_rows = _paper_rows(rows, paper)
    drawn = {name for name, _ in paper_rows}
    notes = [(f"{key} (paper)", paper[key][3], paper[key][0]) for key in NAMED_PAPER_ROWS
             if key in paper and any(key.startswith(name) for name in drawn)]
    plot_versus_nskip(rows, out / "reward_vs_rate.png", nskip=curve,
                      paper_nskip=[(v[3], v[0]) for k, v in paper.items() if k.startswith(("NSKIP", "Baseline"))],
                      paper_rows=paper_rows, notes=notes)
    return rows


NAMED_PAPER_ROWS = ("FUT01β4", "BICHO20β64")
"""The paper's rows named on the figure when their family is drawn: its Cartpole Experiment I settings."""


_PAPER_LEVEL = re.compile(r"\d+(?:\.\d+)?")


def _paper_rows(rows, paper: Mapping) -> dict:
    """The paper's rows of each compared family, by its row-name prefix (``FSA``, ``FUT01β``, ``BICHO20β``)."""
    prefixes = {}
    for r in rows:
        if r["method"] == "baseline":
            continue
        fam = r["method"]
        found = re.match(r"[A-Z]+(\d+)?", gate_label(fam.removesuffix(" (fixed)").removesuffix(" (budget)")))
        if found is None:  # a label that is not the paper's style (a gate of your own)
            continue
        prefixes.setdefault(found.group(0) + ("β" if found.group(1) else ""), fam)
    drawn = {}
    for prefix, fam in prefixes.items():
        pts = [(v[3], v[0]) for k, v in paper.items() if k.startswith(prefix) and _PAPER_LEVEL.fullmatch(k[len(prefix):])]
        if pts:
            drawn[prefix.rstrip("β"), fam] = pts
    return drawn


def _markdown(rows: Sequence[Mapping], split: int) -> str:
    header = ["method", "target", "β / c", "seeds", "rate", "reward", "N-Skip at that rate", "difference [95 % CI]",
              "seeds won", f"rate before / after step {split}"]
    body = []
    for r in rows:
        if math.isnan(r["diff_mean"]):
            nskip_col, diff_col = "outside N-Skip's rates", ""
        else:
            nskip_col = f"{r['nskip_reward_mean']:.1f}"
            diff_col = f"{r['diff_mean']:+.1f} [{r['diff_ci_low']:+.1f}, {r['diff_ci_high']:+.1f}]"
        target = f"{r['target_rate']:.3f}" if isinstance(r["target_rate"], float) else str(r["target_rate"])
        body.append([r["method"], target, r["threshold"], r["seeds"], f"{r['replan_rate']:.3f}",
                     f"{r['reward_mean']:.1f} ± {r['reward_std']:.1f}", nskip_col, diff_col, r["wins"],
                     f"{r['early_rate']:.2f} / {r['late_rate']:.2f}"])
    return markdown_table(header, body)
