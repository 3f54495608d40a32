"""Experiment I as one call: episodes of gated planners on a pre-trained model, the appendix table, the figures.

:func:`run_exp1` loads a checkpoint written by the online trainer (model and
replay buffer) and runs one episode per (gate spec, seed) with a
:class:`~torchrl_aui.gated.GatedPlanner`, through a
:class:`~torchrl_aui.experiments.SweepRunner` (in this process by default,
or on worker processes or a Ray cluster). It writes to ``out``:

* ``episodes.jsonl``: one record per episode (:func:`run_episode`);
* ``table.csv`` and ``table.md``: the paper's appendix columns per spec
  (:func:`table_rows`, :func:`write_table`), next to the paper's numbers
  (:data:`~torchrl_aui.experiments.paper.PAPER`);
* ``reward_vs_replanning.png``, ``trajectory_quality.png`` and
  ``gate_scores.png`` (:func:`write_figures`);
* with ``video_seeds``, ``videos/<label>_seed<k>.mp4`` (``.gif`` without the
  ``video`` extra): the episodes of those seeds, each step where the gate
  replans marked (:mod:`torchrl_aui.viz.video`).

An episode of seed ``k`` runs on env seed ``10000 + k`` with torch seeded by
``k``. Before it, its gate learns from the pre-trained model through the
gate lifecycle: ``gate.on_model_update(model, data)``, where ``data`` is the
checkpoint's replay buffer without its first episode (random actions, not
what the planner sees); FSA takes its step-0 error sample from it, the other
gates of the paper ignore it (:func:`pretrained_gate`). A gate that learns
from the episodes it runs (a :class:`~torchrl_aui.gates.Budget`) first acts
for ``burn_in`` unscored episodes on env seeds ``20000 + i`` (the same for
every seed, run once per process), so that the scored episode starts from a
controller that has seen the model act.

Resuming: finished episodes are appended to ``episodes.jsonl`` under their
``(spec, seed)`` key, so rerunning the same call runs only the missing ones,
even after a kill in the middle of a line. A record without ``"job_key"``
counts as finished by its spec and seed, and stays as it is. A log
holding episodes of another planner config is refused. The table and figures
are made from the episodes of the requested specs and seeds only.

Example (``planner`` overrides the checkpoint preset's planner sizes)::

    from torchrl_aui.experiments import SweepRunner, run_exp1

    result = run_exp1("runs/learning_cartpole/seed0/checkpoint.pt",
                      ["baseline", "nskip:n=3", "fut:beta=4,lookahead=1"], seeds=range(10),
                      out="runs/exp1_cartpole", planner={"population": 200, "particles": 10},
                      runner=SweepRunner(workers=2))
    result.rows[0]["Method"], result.rows[0]["Rw"]
"""
from __future__ import annotations

import copy
import csv
import json
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from .. import keys as K
from ..analysis import EXP1_COLUMNS, exp1_row, prediction_errors, skip_runs, step_marks
from ..factory import make_planner
from ..gated import GatedPlanner, Refresh
from ..gates import GATES, gate_label, parse_gate_spec
from ..io import NUMBER, FolderLock, read_jsonl
from ..tasks import make_env
from ..training.hooks import REFRESH_COUNTERS
from ..training.online import make_refresh as training_refresh
from ..viz.style import new_figure, save_figure
from ..viz.tables import markdown_table
from ..viz.video import FrameCapture, video_name, video_paths, write_clip
from .options import check_gate_specs, check_log_planner, check_planner, check_seeds, device_field
from .paper import PAPER, PAPER_COLUMNS, SWEEPS
from .pretrained import pretrained, pretrained_gate
from .sweep import SweepRunner

__all__ = [
    "BURN_IN", "EPISODE_KEY", "EPISODE_SCHEMA", "TABLE_COLUMNS", "Exp1Result", "episode_jobs", "gate_family", "plan_ages", "plot_gate_scores",
    "plot_reward_vs_replanning", "plot_trajectory_quality", "run_episode", "run_exp1", "table_rows",
    "write_figures", "write_table",
]

EPISODE_KEY = ("spec", "seed")
"""The job fields that identify an episode in ``episodes.jsonl``."""

EPISODE_SCHEMA = {"spec": str, "label": str, "seed": int, "reward": NUMBER, "steps": int, "replans": int,
                  "replanned": str}
"""The fields (and types) every record of ``episodes.jsonl`` must hold."""

TABLE_COLUMNS = ("Method", "seeds", *EXP1_COLUMNS, *PAPER_COLUMNS)
"""The columns of ``table.csv`` and ``table.md``."""

ENV_SEED_OFFSET = 10_000
BURN_IN_SEED_OFFSET = 20_000
BURN_IN = 2
"""Unscored episodes a gate that learns online runs before each scored one (:func:`run_episode`)."""


def run_episode(job: Mapping[str, Any]) -> dict:
    """One Experiment I episode, the job function of :func:`run_exp1`'s sweep.

    Args:
        job: ``{"checkpoint": path, "spec": gate spec, "seed": int}`` and
            optionally ``"planner"``, planner-size overrides
            (:func:`check_planner`), and ``"video"``, a file (``.mp4``,
            ``.gif``) or a stem (the suffix of
            :func:`~torchrl_aui.viz.video.default_formats` is added) to record
            the episode to, its replans marked. The env then renders every
            frame (``render_mode="rgb_array"``); rendering draws no random
            number, so the episode is the same as without, but ``wall``
            includes it. ``"video_env"``: keyword arguments of that env
            (:func:`~torchrl_aui.tasks.make_env`), e.g. ``{"camera_name":
            "front"}``, for the view only. ``"device"``: where the model,
            planner, gate and env tensors live (default ``"cpu"``). None of
            these is part of the job's key (:data:`EPISODE_KEY`).
            ``"burn_in"``: the unscored episodes a gate that learns online
            runs first (default :data:`BURN_IN`; ignored for other gates).
            ``"refresh"``: ``{"gate": spec, **planner overrides}``, a
            :class:`~torchrl_aui.gated.Refresh` whose planner is the
            episode's with those overrides (e.g. ``{"gate": "nskip:n=1",
            "population": 16, "elites": 4, "iterations": 1}``); it is not
            part of :data:`EPISODE_KEY`, so a sweep of refresh settings keys
            its log by it too.

    Returns:
        The episode's record: ``spec``, ``label``, ``seed``, ``planner``,
        ``reward``, ``steps``, ``replans``, ``i`` (mean steps executed
        without replanning), ``wall``, the planner's and gate's times and
        model rows, ``replanned`` (``"0"``/``"1"`` per step), ``score`` (the
        gate's, ``None`` where it was not consulted), ``rewards`` (per step),
        and the prediction error by plan step (``err_sum``, ``err_cnt``,
        ``err_min``), ``burn_in`` (the episodes run before; 0 for a gate
        that does not learn online); with a ``"video"``, ``video``: the files
        written; with a ``"refresh"``, ``refresh`` (the job's), ``refreshed``
        (``"0"``/``"1"`` per step) and the refresh counters
        (``refreshes``, ``refresh_flops``, ``refresh_model_rows``,
        ``refresh_time``).

    Raises:
        KeyError: the job lacks ``checkpoint``, ``spec`` or ``seed``.
    """
    missing = [name for name in ("checkpoint", "spec", "seed") if name not in job]
    if missing:
        raise KeyError(f"an Experiment I job needs {missing}; got {sorted(job)}")
    torch.set_num_threads(1)
    planner_cfg = check_planner(job.get("planner"))
    device = job.get("device", "cpu")
    loaded = pretrained(job["checkpoint"], device)
    preset = loaded.preset.replace(**planner_cfg)
    planner = make_planner(loaded.task, loaded.model, preset)
    policy = GatedPlanner(planner, pretrained_gate(job["spec"], job["checkpoint"], device),
                          make_refresh(job.get("refresh"), loaded, preset, job["checkpoint"], device))
    burn_in = check_burn_in(job.get("burn_in", BURN_IN)) if policy.gate.learns_online else 0
    if burn_in:
        _burn_in(policy, loaded, preset, (job["checkpoint"], job["spec"], json.dumps(planner_cfg, sort_keys=True),
                                          str(device)), burn_in, device)
    video = job.get("video")
    view = {"render_mode": "rgb_array", **job.get("video_env", {})} if video else {}
    env = policy.prepare_env(make_env(loaded.task, device=device, **view))
    capture = FrameCapture() if video else None
    if capture is not None:
        env.append_transform(capture)
    env.set_seed(ENV_SEED_OFFSET + job["seed"])
    torch.manual_seed(job["seed"])
    start = time.perf_counter()
    td = env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
    wall = time.perf_counter() - start
    head = {"spec": job["spec"], "label": gate_label(job["spec"]), "seed": job["seed"], "planner": planner_cfg,
            "burn_in": burn_in}
    record = {**head, **_episode_fields(td, policy, preset.plan_horizon, wall)}
    if policy.refresh is not None:
        record["refresh"] = dict(job["refresh"])
        record["refreshed"] = step_marks(td[K.GATE_REFRESH])
        record.update({name: policy.counters[name] for name in REFRESH_COUNTERS})
    if capture is not None:
        record["video"] = [str(path) for path in write_clip(capture.take(), video)]
    return record


def make_refresh(setting: Mapping[str, Any] | None, loaded, preset, checkpoint, device) -> Refresh | None:
    """The :class:`~torchrl_aui.gated.Refresh` of a job's ``"refresh"`` setting, or ``None``: its gate is a
    pre-trained gate of ``checkpoint`` (:func:`~torchrl_aui.training.online.make_refresh`)."""
    return training_refresh(loaded.task, loaded.model, preset, setting,
                            gate_of=lambda spec: pretrained_gate(spec, checkpoint, device))


_BURNED: dict[tuple, dict] = {}


def _burn_in(policy: GatedPlanner, loaded, preset, key: tuple, episodes: int, device) -> None:
    """Runs ``episodes`` unscored episodes of ``policy`` (env and torch seeds ``20000 + i``); the gate keeps what it learnt.

    The gate's state afterwards is kept per process under ``key`` (with the
    checkpoint's modification time), so the next seed of the same spec
    loads it instead of running the episodes again.
    """
    path = key[0]
    key = (*key, os.stat(path).st_mtime_ns if os.path.exists(path) else None, episodes)
    if key not in _BURNED:
        env = policy.prepare_env(make_env(loaded.task, device=device))
        for i in range(episodes):
            env.set_seed(BURN_IN_SEED_OFFSET + i)
            torch.manual_seed(BURN_IN_SEED_OFFSET + i)
            env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
        _BURNED.clear()
        _BURNED[key] = copy.deepcopy(policy.gate.state_dict())
    else:
        policy.gate.load_state_dict(copy.deepcopy(_BURNED[key]))
    policy.reset_counters()
    policy.gate.reset_counters()


def check_burn_in(value) -> int:
    """``value``, or a ValueError unless it is a whole number >= 0."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"burn_in must be an integer >= 0 (episodes), got {value!r}")
    return value


def _episode_fields(td: TensorDictBase, policy: GatedPlanner, horizon: int, wall: float) -> dict:
    replanned = td[K.GATE_REPLAN].reshape(-1).tolist()
    scores = [float(f"{x:.4g}") if math.isfinite(x) else None for x in td[K.GATE_SCORE].reshape(-1).tolist()]
    err, step = prediction_errors(td)
    err_sum = torch.zeros(horizon).index_add_(0, step, err)
    err_cnt = torch.zeros(horizon).index_add_(0, step, torch.ones_like(err))
    err_min = torch.full((horizon,), float("inf")).scatter_reduce_(0, step, err, "amin")
    runs = skip_runs(replanned)
    counters = policy.counters
    return {
        "reward": float(td["next", "reward"].sum()), "steps": len(replanned), "replans": int(sum(replanned)),
        "i": sum(runs) / len(runs), "wall": wall,
        **{name: counters[name] for name in ("plan_time", "gate_time", "gate_model_rows", "plan_model_rows",
                                             "plan_flops", "gate_flops")},
        "replanned": step_marks(td[K.GATE_REPLAN]), "score": scores,
        "rewards": [round(x, 4) for x in td["next", "reward"].reshape(-1).tolist()],
        "err_sum": err_sum.tolist(), "err_cnt": err_cnt.tolist(),
        "err_min": [x if x != float("inf") else None for x in err_min.tolist()],
    }


def episode_jobs(checkpoint: str | os.PathLike, gates: Sequence[str], seeds: Iterable[int],
                 planner: Mapping[str, Any] | None = None, device="cpu", burn_in: int = BURN_IN) -> list[dict]:
    """The jobs of a sweep: one per (spec, seed), specs outer, with the checkpoint's absolute path.

    A ``device`` other than ``"cpu"`` is the jobs' ``"device"`` field, a
    ``burn_in`` other than :data:`BURN_IN` their ``"burn_in"``.

    Examples:
        >>> [(j["spec"], j["seed"]) for j in episode_jobs("m.pt", ["baseline", "nskip:n=3"], [0, 1])]
        [('baseline', 0), ('baseline', 1), ('nskip:n=3', 0), ('nskip:n=3', 1)]
    """
    path, planner, seeds = os.path.abspath(checkpoint), check_planner(planner), list(seeds)
    extra = {} if check_burn_in(burn_in) == BURN_IN else {"burn_in": burn_in}
    return [{"checkpoint": path, "spec": spec, "seed": seed, "planner": planner, **device_field(device), **extra}
            for spec in gates for seed in seeds]


def _report(job: dict, record: dict) -> None:
    tqdm.write(f"{record['label']} seed {record['seed']}: reward {record['reward']:.1f}, "
               f"{record['replans']} replans")


def _run_jobs(jobs: list[dict], log: Path, planner: dict, runner: SweepRunner, burn_in: int = BURN_IN,
              guard=None) -> list[dict]:
    """The jobs' records in job order: those of the log, and the missing ones run by ``runner``."""
    check_log_planner(log, planner)
    _check_log_burn_in(log, burn_in)
    return runner.run(run_episode, jobs, log, key=EPISODE_KEY, desc="exp1 episodes", schema=EPISODE_SCHEMA,
                      on_result=_report if runner.progress else None, guard=guard)


def _check_log_burn_in(log: Path, burn_in: int) -> None:
    """Refuses a log whose episodes of gates that learn online had another burn-in."""
    other = {r["burn_in"] for r in read_jsonl(log, what="sweep log")
             if isinstance(r, dict) and r.get("burn_in") not in (None, 0, burn_in)}
    if other:
        raise ValueError(f"{log} holds episodes burnt in for {sorted(other)} episodes, not {burn_in}; "
                         f"use another out folder")


@dataclass
class Exp1Result:
    """What :func:`run_exp1` produced.

    Attributes:
        records: one episode record per (spec, seed), specs outer
            (:func:`run_episode`'s fields and ``"job_key"``).
        rows: the table rows, one per spec (:func:`table_rows`).
        paths: the files written: ``table.csv``, ``table.md``, then the figures.
        videos: the videos of ``video_seeds``' episodes, by job order.
    """

    records: list[dict]
    rows: list[dict]
    paths: list[Path] = field(default_factory=list)
    videos: list[Path] = field(default_factory=list)


def run_exp1(checkpoint: str | os.PathLike, gates: Sequence[str] | None, seeds: Iterable[int], *,
             out: str | os.PathLike, planner: Mapping[str, Any] | None = None, runner: SweepRunner | None = None,
             paper: Mapping[str, Sequence[float]] | None = None, plots: bool = True,
             video_seeds: Iterable[int] | None = None, video_env: Mapping[str, Any] | None = None,
             device="cpu", burn_in: int = BURN_IN) -> Exp1Result:
    """Runs Experiment I: one episode per gate spec and seed on a pre-trained model; writes its table and figures.

    Args:
        checkpoint: a checkpoint of :func:`~torchrl_aui.training.train`.
        gates: gate specs (``"nskip:n=3"``, ``"fsa:c=0.9"``,
            ``"fut:beta=4,lookahead=1"``...); ``None``: the task's sweep in
            :data:`~torchrl_aui.experiments.paper.SWEEPS`.
        seeds: the episode seeds (env seed ``10000 + seed``).
        out: the folder of ``episodes.jsonl``, the tables and the figures.
        planner: planner sizes replacing the checkpoint preset's, fields of
            :data:`~torchrl_aui.experiments.options.PLANNER_FIELDS`.
        runner: where the episodes run; default: in this process.
        paper: the paper's rows by label for the table's ``paper`` columns;
            default: the task's in :data:`~torchrl_aui.experiments.paper.PAPER`.
        plots: write the figures.
        video_seeds: seeds (among ``seeds``) whose episodes, of every gate
            spec, are recorded to ``out/videos/<label>_seed<k>.mp4`` (``.gif``
            without the ``video`` extra), each replan marked; the job field
            ``"video"`` of :func:`run_episode`. An episode already in the log
            without its video is run again in this process to record it (the
            same episode: it is seeded from its job); the log keeps its record.
        video_env: keyword arguments of the rendering env for the view, e.g.
            ``{"camera_name": "front"}`` (the job field ``"video_env"``).
        device: where the episodes run (the job field ``"device"``), e.g.
            ``"cuda"``; the records do not depend on it beyond float rounding.
        burn_in: unscored episodes that a gate learning online (a budget)
            runs before each scored one (the job field ``"burn_in"``).

    Returns:
        An :class:`Exp1Result`.

    Raises:
        ValueError: an unknown planner field, no gates and no default sweep
            for the task, a gate spec or seed given twice, a video seed not
            in ``seeds``, or a log in ``out`` holding episodes of another
            planner config.
        TypeError: ``seeds`` is a number (a count) rather than the seeds.
        KeyError, TypeError, ValueError: a bad gate spec (:func:`~torchrl_aui.gates.make_gate`).
        JobError: an episode failed; the finished ones are in the log.
        torchrl_aui.io.FolderLockedError: another process writes ``out``.
        torchrl_aui.io.LoadError: a line of ``episodes.jsonl`` is not an episode record.
    """
    planner = check_planner(planner)
    runner = SweepRunner() if runner is None else runner
    loaded = pretrained(checkpoint)
    task = loaded.task.name
    if gates is None:
        if task not in SWEEPS:
            raise ValueError(f"no default sweep for task {task!r} (there is one for {sorted(SWEEPS)}): pass gates")
        gates = SWEEPS[task]
    seeds = check_seeds(seeds)
    check_gate_specs(gates)
    out = Path(out)
    with FolderLock(out, "exp1") as lock:
        jobs = _with_videos(episode_jobs(checkpoint, gates, seeds, planner, device, burn_in), seeds, video_seeds,
                            out / "videos", video_env)
        records = _run_jobs(jobs, out / "episodes.jsonl", planner, runner, burn_in, guard=lock.check)
        videos = _missing_videos(jobs)
        rows = table_rows(records, gates, PAPER.get(task, {}) if paper is None else paper)
        paths = write_table(rows, out)
        if plots:
            sizes = ", ".join(f"{k} {v}" for k, v in planner.items()) or "preset planner"
            paths += write_figures(records, rows, out, title=f"Experiment I, {task}\n({sizes})")
    return Exp1Result(records, rows, paths, videos)


def _with_videos(jobs: list[dict], seeds: list[int], video_seeds: Iterable[int] | None, folder: Path,
                 video_env: Mapping[str, Any] | None = None) -> list[dict]:
    """``jobs`` with ``"video": <folder>/<label>_seed<k>`` (and ``"video_env"``) on those of ``video_seeds``."""
    if video_seeds is None:
        return jobs
    if video_env is not None and not isinstance(video_env, Mapping):
        raise TypeError(f"video_env is a dict of env keyword arguments, got {video_env!r}")
    if isinstance(video_seeds, int):
        raise TypeError(f"video_seeds is a list of seeds, got {video_seeds!r}")
    wanted = set(video_seeds)
    if wanted - set(seeds):
        raise ValueError(f"video seeds {sorted(wanted - set(seeds))} are not among the seeds {seeds}")
    folder = folder.resolve()
    for job in jobs:
        if job["seed"] in wanted:
            job["video"] = str(folder / f"{video_name(gate_label(job['spec']))}_seed{job['seed']}")
            if video_env:
                job["video_env"] = dict(video_env)
    return jobs


def _missing_videos(jobs: list[dict]) -> list[Path]:
    """The video files of the video jobs, recording again the episodes whose files are missing (logged earlier)."""
    paths = []
    for job in jobs:
        if "video" in job:
            files = video_paths(job["video"])
            if not all(p.exists() for p in files):
                run_episode(job)
            paths += files
    return paths


def table_rows(records: Iterable[Mapping], specs: Sequence[str],
               paper: Mapping[str, Sequence[float]] | None = None) -> list[dict]:
    """One row per spec that has episodes, in ``specs`` order.

    A row holds ``Method`` (the spec's label), ``spec``, ``seeds``, the
    columns of :func:`~torchrl_aui.analysis.exp1_row` over the spec's
    episodes and the paper's row of that label (``None`` where it has none).

    Examples:
        >>> eps = [{"spec": "nskip:n=1", "reward": r, "replans": 5, "steps": 10, "i": 1.0} for r in (1.0, 3.0)]
        >>> row, = table_rows(eps, ["baseline", "nskip:n=1"], {"NSKIP1": (2.5, 0.1, 5.0, 0.5, 1.0)})
        >>> row["Method"], row["seeds"], row["Rw"], row["paper Rw"]
        ('NSKIP1', 2, 2.0, 2.5)
    """
    by_spec = defaultdict(list)
    for record in records:
        by_spec[record["spec"]].append(record)
    paper = paper or {}
    rows = []
    for spec in specs:
        if by_spec.get(spec):
            label = gate_label(spec)
            reference = paper.get(label)
            row = {"Method": label, "spec": spec, "seeds": len(by_spec[spec]), **exp1_row(by_spec[spec])}
            row.update(dict(zip(PAPER_COLUMNS, reference)) if reference else dict.fromkeys(PAPER_COLUMNS))
            rows.append(row)
    return rows


def write_table(rows: Sequence[Mapping], out: str | os.PathLike) -> list[Path]:
    """Writes ``table.csv`` and ``table.md`` (the :data:`TABLE_COLUMNS` of ``rows``) to ``out``; their paths."""
    out = Path(out)
    csv_path, md_path = out / "table.csv", out / "table.md"
    with open(csv_path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(TABLE_COLUMNS)
        writer.writerows([row[c] for c in TABLE_COLUMNS] for row in rows)

    def fmt(value):
        return "–" if value is None else (f"{value:.2f}" if isinstance(value, float) else str(value))

    md_path.write_text(markdown_table(TABLE_COLUMNS, ([row[c] for c in TABLE_COLUMNS] for row in rows), fmt))
    return [csv_path, md_path]


def gate_family(spec: str) -> str:
    """The curve a spec belongs to: its gate and its parameters other than the gate's threshold.

    The baseline belongs to N-Skip's family (``n=0``).

    Examples:
        >>> gate_family("fut:beta=4,lookahead=1"), gate_family("fsa:c=0.9")
        ('fut:lookahead=1', 'fsa')
        >>> gate_family("baseline") == gate_family("nskip:n=3")
        True
    """
    name, params = parse_gate_spec(spec)
    threshold = getattr(GATES.get(name), "threshold_name", "")
    rest = sorted((k, v) for k, v in params.items() if k != threshold)
    return name + (":" + ",".join(f"{k}={v}" for k, v in rest) if rest else "")


def _is_reference(spec: str) -> bool:
    """Whether ``spec`` is of the baseline's family (N-Skip), drawn as the reference."""
    return gate_family(spec) == gate_family("baseline")


def plan_ages(replanned: str) -> list[int]:
    """At every step, the age of the plan the gate judged: steps since that plan was made.

    A replan step gets the age of the plan it dropped; step 0 (no plan yet) gets 0.

    Examples:
        >>> plan_ages("1001010")
        [0, 1, 2, 3, 1, 2, 1]
    """
    ages, age = [], None
    for flag in replanned:
        judged = 0 if age is None else age + 1
        ages.append(judged)
        age = 0 if flag == "1" else judged
    return ages


def _figure(size: tuple[float, float]):
    fig = new_figure(size)
    return fig, fig.subplots()


def plot_reward_vs_replanning(rows: Sequence[Mapping], path: str | os.PathLike, title: str = "") -> Path:
    """Reward (mean ± std over seeds) against replanning rate, one curve per :func:`gate_family`.

    N-Skip and the baseline make one dashed reference curve. ``rows`` are
    :func:`table_rows`'.
    """
    families = defaultdict(list)
    for row in rows:
        families[gate_family(row["spec"])].append(row)
    reference, baseline = gate_family("baseline"), parse_gate_spec("baseline")
    fig, ax = _figure((7, 4.5))
    for family, members in families.items():
        members = sorted(members, key=lambda r: r["RcPer"])
        style = dict(marker="s", ls="--") if family == reference else dict(marker="o")
        with_baseline = any(parse_gate_spec(r["spec"]) == baseline for r in members)
        ax.errorbar([r["RcPer"] * 100 for r in members], [r["Rw"] for r in members],
                    yerr=[r["RwSTD"] for r in members], label=family + (" and baseline" if with_baseline else ""),
                    capsize=2, ms=4, **style)
    ax.set_xlabel("replanning rate [% of steps]")
    ax.set_ylabel("episode reward (mean ± std over seeds)")
    ax.set_title(title)
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_trajectory_quality(records: Sequence[Mapping], path: str | os.PathLike) -> Path | None:
    """Mean and smallest prediction error against steps executed without replanning, over the N-Skip episodes.

    ``None`` (and no file) when ``records`` holds no episode of N-Skip or the baseline.
    """
    reference = [r for r in records if _is_reference(r["spec"])]
    if not reference:
        return None
    horizon = len(reference[0]["err_sum"])
    tot, cnt, low = torch.zeros(horizon), torch.zeros(horizon), torch.full((horizon,), float("inf"))
    for r in reference:
        tot += torch.tensor(r["err_sum"])
        cnt += torch.tensor(r["err_cnt"])
        low = torch.minimum(low, torch.tensor([float("inf") if x is None else x for x in r["err_min"]]))
    keep = cnt > 0
    fig, ax = _figure((6, 4))
    ax.plot(torch.arange(horizon)[keep], (tot / cnt.clamp_min(1))[keep], marker="o", label="mean error")
    ax.plot(torch.arange(horizon)[keep], low[keep], marker="v", label="min error")
    ax.axhline(float(tot[0] / cnt[0].clamp_min(1)), color="gray", ls="--", label="mean error at step 0")
    ax.set_xlabel("steps executed without replanning")
    ax.set_ylabel("||s - ŝ|| (N-Skip episodes)")
    ax.set_title("trajectory quality")
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def plot_gate_scores(records: Sequence[Mapping], path: str | os.PathLike, min_count: int = 5) -> Path | None:
    """Mean gate score against the age of the judged plan, one curve per label (N-Skip's episodes left out).

    Only ages seen at least ``min_count`` times with a positive mean are
    drawn. ``None`` (and no file) when no record has scores.
    """
    scored = [r for r in records if r.get("score") and r.get("replanned") and not _is_reference(r["spec"])]
    if not scored:
        return None
    fig, ax = _figure((6.5, 4))
    for label in dict.fromkeys(r["label"] for r in scored):
        by_age = defaultdict(list)
        for r in (r for r in scored if r["label"] == label):
            for age, score in zip(plan_ages(r["replanned"]), r["score"]):
                if score is not None and age > 0:
                    by_age[age].append(score)
        mean = {a: sum(v) / len(v) for a, v in by_age.items() if len(v) >= min_count}
        ages = sorted(a for a, m in mean.items() if m > 0)
        if ages:
            ax.plot(ages, [mean[a] for a in ages], marker=".", label=label)
    ax.set_yscale("log")
    ax.set_xlabel("age of the judged plan [steps since it was made]")
    ax.set_ylabel("mean gate score")
    ax.set_title(f"gate score against plan age (ages seen ≥ {min_count} times; replans included)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def write_figures(records: Sequence[Mapping], rows: Sequence[Mapping], out: str | os.PathLike,
                  title: str = "") -> list[Path]:
    """``reward_vs_replanning.png``, ``trajectory_quality.png`` and ``gate_scores.png`` in ``out``; the paths written.

    The last two are left out when no episode is of N-Skip, or none has gate scores.
    """
    out = Path(out)
    paths = [plot_reward_vs_replanning(rows, out / "reward_vs_replanning.png", title),
             plot_trajectory_quality(records, out / "trajectory_quality.png"),
             plot_gate_scores(records, out / "gate_scores.png")]
    return [p for p in paths if p is not None]
