"""Threshold calibration: the search for the gate threshold that gives a target replanning rate.

:func:`calibrate_threshold` runs rollouts of a gated planner and moves one
gate hyper-parameter until the rate is reached; the per-run arithmetic is in
:mod:`torchrl_aui.gates.calibrate` (:func:`~torchrl_aui.gates.calibrate.threshold_for_rate`,
:func:`~torchrl_aui.gates.calibrate.pooled_threshold`).

:func:`calibrate_gates` is the calibration experiment on a pre-trained
checkpoint: one :func:`calibrate_job` per (gate spec, target), run and
resumed by a :class:`~torchrl_aui.experiments.SweepRunner`, then checked on
fresh episodes and written as ``calibration.json`` and ``calibration.md``.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from ..factory import make_planner
from ..gated import GatedPlanner
from ..gates import GATES, ReplanGate, gate_label, make_gate, parse_gate_spec
from ..gates.calibrate import pooled_threshold, threshold_for_rate
from ..io import NUMBER, FolderLock, read_jsonl
from ..tasks import make_env
from ..viz.tables import markdown_table
from .options import check_gate_list, check_log_planner, check_planner, check_positive_int, check_rates
from .pretrained import pretrained, pretrained_gate
from .sweep import KEY_FIELD, SweepRunner, job_key

__all__ = ["CalibrationResult", "calibrate_threshold", "CalibrationTable", "calibrate_gates", "calibrate_job",
           "read_calibration", "write_calibration", "calibration_markdown", "CALIBRATION_KEY", "CALIBRATION_SCHEMA", "CHECK_SEED0"]


@dataclass
class CalibrationResult:
    """Outcome of :func:`calibrate_threshold`.

    Attributes:
        threshold: the chosen value of the gate's hyper-parameter (``c``,
            ``beta`` or ``n``): the tried value whose rate came closest
            (with ``pool=True``: whose rate on a monotone fit of all the
            runs came closest).
        rate: the replanning rate it achieved on its calibration rollouts
            (with ``pool=True``: its fitted rate).
        target: the rate asked for.
        history: ``(threshold, rate)`` for every run, in order.
    """

    threshold: float
    rate: float
    target: float
    history: list[tuple[float, float]] = field(default_factory=list)


def _secant(history: list[tuple[float, float]], target: float, proposal: float) -> float:
    """Refines ``proposal`` by the secant through the two latest runs, in log-threshold.

    The score quantiles of one run underestimate the move needed, because
    skipping more makes later plan steps (and their scores) more common;
    the rate measured at two thresholds shows how far it really moves. Used
    only when both thresholds are positive and the rate fell as the
    threshold rose (a noisy inversion keeps the quantile proposal); the step
    is capped at a factor 4.
    """
    if len(history) < 2:
        return proposal
    (t_a, r_a), (t_b, r_b) = history[-2], history[-1]
    if t_a <= 0 or t_b <= 0 or t_a == t_b or r_a == r_b:
        return proposal
    slope = (r_b - r_a) / (math.log(t_b) - math.log(t_a))
    if slope >= 0:
        return proposal
    step = (target - r_b) / slope
    return float(t_b * math.exp(max(min(step, math.log(4.0)), -math.log(4.0))))


def _accepts(gate_factory: Callable[[float], ReplanGate], value: float) -> bool:
    """Whether the gate takes the threshold ``value`` (the secant may step past a bounded range: FSA's ``c <= 1``)."""
    try:
        gate_factory(value)
    except ValueError:
        return False
    return True


def _run(env: EnvBase, policy, steps: int, episodes: int, gate: ReplanGate, seed: int | None) -> TensorDictBase:
    keys = gate.keys
    if seed is not None:
        env.set_seed(seed)
        torch.manual_seed(seed)
    out = []
    for _ in range(episodes):
        td = env.rollout(steps, policy=policy, break_when_any_done=True)
        out.append(td.select(keys["replan"], keys["score"]).reshape(-1))
    return torch.cat(out)


@torch.no_grad()
def calibrate_threshold(
    env: EnvBase,
    planner,
    gate_factory: Callable[[float], ReplanGate],
    target_rate: float,
    *,
    initial: float,
    steps: int = 200,
    episodes: int = 1,
    iterations: int = 5,
    tol: float = 0.02,
    seed: int | None = 0,
    on_run: Callable[[float, float], None] | None = None,
    pool: bool = False,
) -> CalibrationResult:
    """Finds the threshold of ``gate_factory(threshold)`` that replans ``target_rate`` of the steps.

    Each iteration runs ``episodes`` rollouts of at most ``steps`` steps with
    a :class:`~torchrl_aui.gated.GatedPlanner` of ``planner`` and the current
    gate, records the gate's scores and forced replans, and picks the score
    threshold that would have given the target rate on those scores
    (:func:`threshold_for_rate`), converted to the gate's hyper-parameter by
    :meth:`~torchrl_aui.gates.ReplanGate.threshold_from_score`. Since
    skipping more lets scores grow (plans age), it reruns with the new value
    until the achieved rate is within ``tol`` of the target or ``iterations``
    runs are spent. Every run reseeds ``env`` and torch with ``seed``, so
    all thresholds are tried on the same initial states: the rates of two
    runs then differ by the threshold alone, not by which episodes were
    drawn (a gate whose rate varies a lot between episodes, such as BICHO,
    otherwise sends the search back and forth); once a value too strict and one too loose are known, a
    proposal outside them is replaced by their midpoint. A secant step to a
    value the gate refuses (``gate_factory`` raises ``ValueError``, e.g. FSA's
    percentile ``c > 1``) is dropped for the quantile proposal. The best run is
    returned. Rates count every step, so the forced replans after resets and
    used-up plans bound what can be reached (at least ``1 / H``).

    Args:
        env: the env to calibrate on (it gets an ``InitTracker`` and the
            primer appended in place when it is a ``TransformedEnv``).
        planner: the :class:`~torchrl_aui.planners.CEMPlanner`.
        gate_factory: builds a gate from a threshold value, e.g.
            ``lambda c: CB(c)`` or ``lambda c: FSA(c).calibrate(errors)``.
        target_rate: the wanted fraction of steps that replan, in ``(0, 1]``.
        initial: the threshold of the first run.
        steps: maximum steps per rollout.
        episodes: rollouts per iteration.
        iterations: maximum number of runs.
        tol: accepted distance between achieved and target rate.
        seed: the seed of every run's episodes; ``None`` lets the runs draw
            new episodes from the env's and torch's current generators.
        pool: choose among the tried thresholds by
            :func:`~torchrl_aui.gates.calibrate.pooled_threshold` (an isotonic fit of
            every run's rate against its threshold) instead of the run
            closest to the target. A threshold that makes an episode fail can
            replan as often as a stricter one that does not, so single runs
            are noisy near a gate's breaking point; the fit pools them.
        on_run: called with ``(threshold, rate)`` after every run, e.g. to
            show progress.

    Returns:
        A :class:`CalibrationResult`.

    Examples:
        >>> import torch
        >>> from torchrl_aui import make_env
        >>> from torchrl_aui.factory import make_planner
        >>> from torchrl_aui.gates import NSkip
        >>> from torchrl_aui.experiments import calibrate_threshold
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> model = ProbabilisticEnsemble(4, 1, ensemble_size=1, hidden=8, num_layers=1)
        >>> planner = make_planner("pets_cartpole", model, population=8, elites=2, iterations=1,
        ...                        particles=1, plan_horizon=5)
        >>> result = calibrate_threshold(make_env("pets_cartpole", seed=0), planner,
        ...                              lambda n: NSkip(int(n)), 0.5, initial=0, steps=8, tol=0.0)
        >>> result.threshold, result.rate, result.history
        (1, 0.5, [(0, 1.0), (1, 0.5)])
    """
    if not 0.0 < target_rate <= 1.0:
        raise ValueError(f"target_rate must be in (0, 1], got {target_rate}")
    if steps < 1 or episodes < 1 or iterations < 1:
        raise ValueError("steps, episodes and iterations must be >= 1")
    gate = gate_factory(initial)
    if not isinstance(gate, ReplanGate):
        raise TypeError(f"gate_factory must return a ReplanGate, got {type(gate).__name__}")
    policy = GatedPlanner(planner, gate)
    env = policy.prepare_env(env)
    threshold = initial
    history: list[tuple[float, float]] = []
    strict_side, loose_side = -math.inf, math.inf
    for it in range(iterations):
        if it:
            gate = gate_factory(threshold)
            policy = GatedPlanner(planner, gate)
        data = _run(env, policy, steps, episodes, gate, seed)
        replan = data.get(gate.keys["replan"]).reshape(-1)
        score = data.get(gate.keys["score"]).reshape(-1).float()
        total = replan.numel()
        rate = float(replan.float().mean())
        history.append((threshold, rate))
        if on_run is not None:
            on_run(threshold, rate)
        if abs(rate - target_rate) <= tol:
            break
        if rate > target_rate:
            strict_side = max(strict_side, threshold)
        else:
            loose_side = min(loose_side, threshold)
        forced = int((replan & torch.isnan(score)).sum())
        value = threshold_for_rate(score, forced, total, target_rate, gate.strict)
        if math.isnan(value):
            break
        proposal = gate.threshold_from_score(value)
        if isinstance(proposal, float):
            refined = _secant(history, target_rate, proposal)
            proposal = refined if refined == proposal or _accepts(gate_factory, refined) else proposal
        if not strict_side < proposal < loose_side and math.isfinite(strict_side) and math.isfinite(loose_side):
            proposal = type(proposal)((strict_side + loose_side) / 2)
        if any(proposal == t for t, _ in history):
            break
        threshold = proposal
    if pool:
        best_threshold, best_rate = pooled_threshold(history, target_rate)
        best_threshold = next(t for t, _ in history if float(t) == best_threshold)  # keep the gate's type (int n)
    else:
        best_threshold, best_rate = min(history, key=lambda h: abs(h[1] - target_rate))
    return CalibrationResult(best_threshold, best_rate, target_rate, history)


# ------------------------------------------------------------------ the calibration experiment

CALIBRATION_KEY = ("spec", "target")

CALIBRATION_SCHEMA = {"spec": str, "gate": str, "target": NUMBER, "threshold": NUMBER, "calibration_rate": NUMBER,
                      "check_rate": NUMBER, "check_rewards": list}
"""The fields (and types) every record of ``calibration.jsonl`` must hold."""
"""The fields of a calibration job (and of its record) that identify it in ``calibration.jsonl``."""

CHECK_SEED0 = 1000
"""Check episode ``k`` of a calibrated threshold uses seed ``CHECK_SEED0 + k``, unseen in calibration (seed 0)."""

TOLERANCE = 0.02
"""The calibration search stops once the rate is this close to the target (:func:`calibrate_threshold`'s ``tol``)."""

WITHIN = 0.05
"""A calibration *meets* its target when the check episodes' rate is this close to it (``within_5pp``)."""


def _calibration_spec(spec: str) -> tuple[str, dict]:
    """``(name, params)`` of a gate spec to calibrate: a registered gate, its threshold left out."""
    name, params = parse_gate_spec(spec)
    if name not in GATES:
        raise KeyError(f"gate spec {spec!r}: unknown gate {name!r}; known gates: {sorted(GATES)}")
    threshold = GATES[name].threshold_name
    if not threshold:
        raise ValueError(f"gate spec {spec!r}: gate {name!r} ({GATES[name].__name__}) has no threshold_name, "
                         f"so there is no threshold to calibrate")
    if threshold in params:
        raise ValueError(f"gate spec {spec!r} sets {threshold!r}, the threshold that calibration chooses; "
                         f"leave it out, e.g. {_without(name, params, threshold)!r}")
    return name, params


def _without(name: str, params: dict, drop: str) -> str:
    rest = ",".join(f"{k}={v}" for k, v in params.items() if k != drop)
    return name + (":" + rest if rest else "")


def _gate_factory(spec: str, checkpoint: str) -> Callable[[float], ReplanGate]:
    """Builds the gate of ``spec`` at a threshold, refitted to the checkpoint's model and planner data."""
    name, params = _calibration_spec(spec)
    threshold = GATES[name].threshold_name
    return lambda value: pretrained_gate((name, {**params, threshold: value}), checkpoint)


@torch.no_grad()
def _check(policy: GatedPlanner, task, steps: int, episodes: int) -> tuple[list[float], list[float]]:
    """The replanning rate and reward of ``episodes`` fresh episodes (seeds ``CHECK_SEED0``..)."""
    rates, rewards = [], []
    for k in range(episodes):
        env = policy.prepare_env(make_env(task))
        env.set_seed(CHECK_SEED0 + k)
        torch.manual_seed(CHECK_SEED0 + k)
        policy.reset_counters()
        td = env.rollout(steps, policy=policy)
        rates.append(policy.replan_rate)
        rewards.append(float(td["next", "reward"].sum()))
    return rates, rewards


def calibrate_job(job: Mapping[str, Any]) -> dict:
    """Calibrates one gate spec to one target rate on a checkpoint, then checks it on fresh episodes.

    The job function of :func:`calibrate_gates` (top-level, so that worker
    processes and Ray receive it by name). It loads the checkpoint, builds
    the planner with the preset's sizes and the ``planner`` overrides, and
    runs :func:`calibrate_threshold` from the gate class's
    :attr:`~torchrl_aui.gates.ReplanGate.initial_threshold` on ``episodes``
    episodes of seed 0, with ``tol`` :data:`TOLERANCE`. Every gate it builds
    first gets :meth:`~torchrl_aui.gates.ReplanGate.on_model_update` with
    the checkpoint's model and buffer minus its random first episode (FSA
    takes its error sample from it; other gates ignore it). The chosen
    threshold then runs ``check_episodes`` episodes of seeds
    :data:`CHECK_SEED0`... .

    Args:
        job: ``checkpoint`` (path), ``spec`` (a gate spec without its
            threshold), ``target`` (rate), ``episodes``, ``iterations``,
            ``check_episodes``; optional ``planner`` (preset overrides of
            :data:`~torchrl_aui.experiments.options.PLANNER_FIELDS`) and ``verbose`` (print every search run).

    Returns:
        The record: ``spec``, ``gate`` (label at the chosen threshold),
        ``target``, ``threshold``, ``calibration_rate``,
        ``calibration_episodes``, ``check_rate`` (mean over the check
        episodes), ``check_rates``, ``check_rewards``, ``within_5pp``,
        ``history`` (``[threshold, rate]`` per search run) and, with
        overrides, ``planner``.
    """
    torch.set_num_threads(1)
    spec, target, episodes = job["spec"], float(job["target"]), int(job["episodes"])
    overrides = dict(job.get("planner") or {})
    loaded = pretrained(job["checkpoint"])
    task, preset = loaded.task, loaded.preset
    planner = make_planner(task, loaded.model, preset, **overrides)
    factory = _gate_factory(spec, str(job["checkpoint"]))
    name, params = _calibration_spec(spec)
    cls = GATES[name]

    def report(threshold, rate):
        print(f"{spec} target {target:.2f}: {cls.threshold_name} {threshold:.4g} -> rate {rate:.3f} "
              f"on {episodes} episodes", flush=True)

    res = calibrate_threshold(make_env(task), planner, factory, target, initial=cls.initial_threshold,
                              steps=preset.task_horizon, episodes=episodes, iterations=int(job["iterations"]),
                              tol=TOLERANCE, seed=0, on_run=report if job.get("verbose") else None)
    rates, rewards = _check(GatedPlanner(planner, factory(res.threshold)), task, preset.task_horizon,
                            int(job["check_episodes"]))
    check = sum(rates) / len(rates)
    record = {"spec": spec, "gate": gate_label((name, {**params, cls.threshold_name: round(res.threshold, 4)})),
              "target": target, "threshold": res.threshold, "calibration_rate": res.rate,
              "calibration_episodes": episodes, "check_rate": check, "check_rates": rates,
              "check_rewards": rewards, "within_5pp": abs(check - target) <= WITHIN, "history": res.history}
    if overrides:
        record["planner"] = overrides
    return record


@dataclass
class CalibrationTable:
    """What :func:`calibrate_gates` returns: every calibration of its folder, in table order.

    Attributes:
        records: one dict per (gate spec, target), as :func:`calibrate_job`
            returns it, sorted by spec then falling target: every record of
            the folder's ``calibration.jsonl``, also those of earlier calls
            with other gates or targets.
        out: the folder holding ``calibration.jsonl``, ``calibration.json``
            and ``calibration.md`` (``None`` when not written).
    """

    records: list[dict]
    out: Path | None = None

    def markdown(self) -> str:
        """The table of ``calibration.md``; see :func:`calibration_markdown`."""
        return calibration_markdown(self.records)

    def record(self, spec: str, target: float) -> dict:
        """The record of ``spec`` at ``target``; a KeyError lists the (spec, target) pairs there are."""
        for r in self.records:
            if r["spec"] == spec and r["target"] == float(target):
                return r
        raise KeyError(f"no calibration of {spec!r} at target {target}; there are "
                       f"{[(r['spec'], r['target']) for r in self.records]}")

    def threshold(self, spec: str, target: float) -> float:
        """The threshold chosen for ``spec`` at ``target``."""
        return self.record(spec, target)["threshold"]


def calibration_markdown(records: Sequence[Mapping]) -> str:
    """The markdown table of calibration records: threshold, rates, their spread and the check reward.

    Examples:
        >>> record = {"gate": "NSKIP1", "target": 0.5, "threshold": 1, "calibration_episodes": 1,
        ...           "calibration_rate": 0.5, "check_rate": 0.5, "check_rates": [0.5, 0.5],
        ...           "check_rewards": [-3.0, -5.0], "within_5pp": True}
        >>> print(calibration_markdown([record]).splitlines()[-1])
        | NSKIP1 | 0.50 | 1 | 1 / 2 | 0.500 | 0.500 | 0.000 | 0.50-0.50 | yes | -4.0 |
    """
    header = ["gate", "target", "threshold", "episodes (calibration / check)", "rate (calibration)",
              "rate (check seeds)", "s.e.", "per-episode range", "within ±5 pp", "check reward"]
    rows = []
    for r in records:
        rates = torch.tensor(r["check_rates"], dtype=torch.float64)
        se = float(rates.std() / len(rates) ** 0.5) if len(rates) > 1 else float("nan")
        rows.append([r["gate"], f"{r['target']:.2f}", f"{r['threshold']:.4g}",
                     f"{r['calibration_episodes']} / {len(rates)}", f"{r['calibration_rate']:.3f}",
                     f"{r['check_rate']:.3f}", f"{se:.3f}", f"{rates.min():.2f}-{rates.max():.2f}",
                     "yes" if r["within_5pp"] else "no", f"{sum(r['check_rewards']) / len(r['check_rewards']):.1f}"])
    return markdown_table(header, rows)


def read_calibration(log: str | os.PathLike) -> list[dict]:
    """The records of a ``calibration.jsonl``, one per (spec, target), in table order, without their job key."""
    records, seen = [], set()
    for r in read_jsonl(log, what="calibration log", schema=CALIBRATION_SCHEMA):
        k = job_key(r, CALIBRATION_KEY)
        if k not in seen:
            seen.add(k)
            records.append({f: v for f, v in r.items() if f != KEY_FIELD})
    return sorted(records, key=lambda r: (r["spec"], -r["target"]))


def write_calibration(records: Sequence[Mapping], out: str | os.PathLike) -> CalibrationTable:
    """Writes ``out/calibration.json`` (the records) and ``out/calibration.md`` (:func:`calibration_markdown`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = [dict(r) for r in records]
    (out / "calibration.json").write_text(json.dumps(records, indent=2))
    (out / "calibration.md").write_text(calibration_markdown(records))
    return CalibrationTable(records, out)


def _calibration_jobs(checkpoint: str, gates: Sequence[str], targets: Sequence[float], episodes: int,
                      iterations: int, check_episodes: int, planner: dict, verbose: bool) -> list[dict]:
    gates = check_gate_list(gates)
    targets = check_rates(targets)
    for spec in gates:
        name, params = _calibration_spec(spec)
        make_gate((name, {**params, GATES[name].threshold_name: GATES[name].initial_threshold}))
    check_planner(planner)
    sizes = {"episodes": episodes, "iterations": iterations, "check_episodes": check_episodes}
    for name, value in sizes.items():
        check_positive_int(name, value)
    return [{"checkpoint": checkpoint, "spec": spec, "target": float(target), **sizes, "planner": planner,
             "verbose": verbose} for spec in gates for target in targets]


def calibrate_gates(checkpoint: str | os.PathLike, gates: Sequence[str], targets: Sequence[float], *,
                    out: str | os.PathLike, episodes: int = 6, iterations: int = 8, check_episodes: int = 10,
                    planner: Mapping[str, Any] | None = None, runner: SweepRunner | None = None) -> CalibrationTable:
    """The calibration experiment: a threshold per (gate spec, target rate), checked on fresh episodes.

    Runs :func:`calibrate_job` for every pair through ``runner``, logging
    each finished pair to ``out/calibration.jsonl`` (key
    :data:`CALIBRATION_KEY`): a rerun skips the pairs there, so an
    interrupted call resumes, and one with more gates or targets adds only
    those. Records without ``job_key`` resume the same way, keyed by spec
    and target. Then
    ``calibration.json`` and ``calibration.md`` are written over every
    record of the log.

    Which threshold a gate has, where its search starts and what it needs
    from the model is asked of the gate class (``threshold_name``,
    ``initial_threshold``, ``on_model_update``), so a gate added with
    :func:`~torchrl_aui.gates.register_gate` calibrates like the built-in ones.

    Args:
        checkpoint: a checkpoint written by :func:`~torchrl_aui.training.train`.
        gates: gate specs without their threshold, e.g. ``["fut:lookahead=1", "fsa", "nskip"]``.
        targets: replanning rates in ``(0, 1]``.
        out: the folder of the log and tables.
        episodes: calibration episodes per search run (seed 0, the same for every run).
        iterations: search runs at most.
        check_episodes: episodes of the chosen threshold on seeds
            :data:`CHECK_SEED0`, ``CHECK_SEED0 + 1``...
        planner: overrides of the checkpoint preset's :data:`~torchrl_aui.experiments.options.PLANNER_FIELDS`,
            e.g. ``{"population": 200}``; a folder holds one planner's calibrations.
        runner: where the jobs run; default one job at a time in this process.
            With ``runner.progress``, every search run and finished pair is printed.

    Returns:
        The :class:`CalibrationTable` of the folder.

    Raises:
        KeyError: an unknown gate name.
        TypeError, ValueError: bad gates, targets, sizes or planner fields (the
            message names the value and what is accepted); a gate spec that
            sets its threshold; a folder calibrated with another planner.
        torchrl_aui.experiments.JobError: a pair failed; the finished ones stay logged.
    """
    runner = SweepRunner() if runner is None else runner
    planner = dict(planner or {})
    jobs = _calibration_jobs(str(checkpoint), gates, targets, episodes, iterations, check_episodes, planner,
                             runner.progress)
    pretrained(checkpoint).preset.replace(**planner)
    log = Path(out) / "calibration.jsonl"
    with FolderLock(out, "calibrate") as lock:
        check_log_planner(log, planner)
        return _calibrate_locked(jobs, log, out, runner, lock)


def _calibrate_locked(jobs: list[dict], log: Path, out, runner: SweepRunner, lock: FolderLock) -> "CalibrationTable":
    """:func:`calibrate_gates` once it holds ``out``."""

    def summary(job, r):
        from tqdm.auto import tqdm

        tqdm.write(f"{r['gate']:>20}  target {r['target']:.2f}  calibration {r['calibration_rate']:.3f}  "
                   f"check {r['check_rate']:.3f} ({'ok' if r['within_5pp'] else 'MISS'})  "
                   f"reward {sum(r['check_rewards']) / len(r['check_rewards']):.1f}")

    runner.run(calibrate_job, jobs, log, key=CALIBRATION_KEY, on_result=summary if runner.progress else None,
               desc="calibration", schema=CALIBRATION_SCHEMA, guard=lock.check)
    return write_calibration(read_calibration(log), out)
