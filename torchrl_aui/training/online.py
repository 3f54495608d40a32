"""Online PETS / AUI training (the paper's Algorithm 1 with ``trainModel``) on TorchRL parts.

:func:`train` wires a TorchRL ``Collector`` (one episode per batch, the
first one random), a ``ReplayBuffer`` over ``LazyTensorStorage`` and
TorchRL's ``Trainer``, and assembles the run from the trainer hooks of
:mod:`torchrl_aui.training.hooks`: after every episode they fit the
ensemble for ``epochs`` bootstrap epochs on the whole buffer, refresh the
gate, record the metrics, checkpoint and seed the next episode.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.trainers import Trainer, TrainerHookBase
from torchrl.trainers.trainers import DefaultOptimizationStepper

from ..factory import make_model, make_planner
from ..gated import GatedPlanner, Refresh
from ..gates import ReplanGate, make_gate
from ..gates.registry import describe_gate
from ..io import FolderLock, provenance
from ..models.train import EnsembleNLLLoss
from ..planners.cem import CEMPlanner
from ..tasks.task import PLANNER_FIELDS, Preset, Task, check_task_horizon, get_task, make_env
from .accounting import StepTimer
from .checkpoint import CheckpointError, load_checkpoint, td_from_plain
from .hooks import (
    METRICS, REFRESH_COUNTERS, Checkpointing, EpisodeMetrics, EpisodeSeeding, EpisodeVideo, GateRefresh, ModelFit,
    RunContext, StoreTransitions,
)

__all__ = ["train", "load_pretrained", "RunResult", "METRICS"]


@dataclass
class RunResult:
    """What :func:`train` returns: the per-episode metrics rows and the trained parts."""

    rows: list[dict]
    model: torch.nn.Module
    planner: CEMPlanner
    policy: TensorDictModuleBase
    out_dir: Path

    @property
    def rewards(self) -> list[float]:
        return [r["episode_reward"] for r in self.rows]


def train(
    task: Task | str = "pets_cartpole",
    preset: Preset | str = "cpu",
    *,
    episodes: int | None = None,
    seed: int = 0,
    out_dir: str | Path | None = None,
    resume: bool = False,
    gate: str | ReplanGate = "baseline",
    refit_window: int = 2000,
    logger: str | None = "csv",
    device: str | torch.device = "cpu",
    progress: bool = True,
    hooks: Sequence[TrainerHookBase] = (),
    video: int | Sequence[int] | None = None,
    keep_checkpoints: Sequence[int] = (),
    refresh: Mapping[str, Any] | None = None,
    **preset_overrides,
) -> RunResult:
    """Trains PETS (or a gated planner) from scratch, one episode per iteration.

    Iteration 0 collects one random episode; each later iteration first fits
    the ensemble for ``preset.epochs`` epochs on the whole buffer, then
    collects one episode with the planner. After every iteration a
    checkpoint (model, normaliser, optimiser, buffer, metrics, iteration,
    hook states) is written atomically to ``out_dir/checkpoint.pt``;
    ``resume=True`` continues from it. Each episode's initial state and
    planning noise are seeded from ``(seed, iteration)``, so a resumed run
    repeats the uninterrupted one.

    The checkpoint also records what defines the run: the task, every
    preset field (after ``preset_overrides``), the seed, the gate (by
    :func:`~torchrl_aui.gates.registry.describe_gate`: its class and
    hyper-parameters, whether given as a spec or an object), the device and,
    with a gate that refits on model updates (FSA), ``refit_window``. A
    resume that differs in any of them would not repeat the run, so it raises one
    :class:`~torchrl_aui.training.CheckpointError` listing every differing
    field with its checkpoint and its new value. ``episodes`` may differ
    (a resume with more episodes extends the run); ``out_dir``, ``logger``,
    ``progress``, ``hooks`` and ``video`` do not define the run.

    Args:
        task, preset: registry names or objects.
        episodes: planner episodes after the random one (default
            ``preset.online_episodes``).
        seed: run seed.
        out_dir: where ``metrics.csv``, ``decisions.jsonl`` (which steps of
            each episode replanned), the logger's files and the checkpoint go.
        resume: continue from ``out_dir/checkpoint.pt``.
        gate: the replanning gate, a spec for :func:`~torchrl_aui.gates.make_gate`
            (``"baseline"`` = PETS, ``"bicho:beta=8,lookahead=10"``...) or a
            gate object. The acting policy is a
            :class:`~torchrl_aui.gated.GatedPlanner` of the CEM planner and it.
        refit_window: after every model fit the gate's
            :meth:`~torchrl_aui.gates.ReplanGate.on_model_update` gets the
            last ``refit_window`` transitions (FSA recomputes its step-0
            error distribution on them): a sliding window of the data so far.
        logger: a TorchRL logger kind (``"csv"``, ``"tensorboard"``,
            ``"wandb"``, ``"mlflow"``) or ``None``.
        device: device of model and planning.
        progress: show a progress bar.
        hooks: extra ``torchrl.trainers.TrainerHookBase`` hooks, each
            registered with ``hook.register(trainer, name)`` after the
            built-in ones (:mod:`torchrl_aui.training.hooks` says when each
            op runs), ``name`` being its class name (``_2``, ``_3``... for
            repeats). Their ``state_dict()`` is saved in every checkpoint
            and restored on resume.
        video: record episodes as videos in ``out_dir/videos/iteration<NNN>.mp4``
            (``.gif`` without the ``video`` extra; :mod:`torchrl_aui.viz.video`), each
            step where the gate replans marked: an int ``k`` records every
            ``k``-th planner episode (iterations ``k``, ``2k``, ...) and the
            last one; a list records those iterations (0: the random episode).
            The env is then built with ``render_mode="rgb_array"`` and an
            :class:`~torchrl_aui.training.hooks.EpisodeVideo` hook renders the
            recorded episodes only; rendering draws no random number, so the
            run is the same as without video. ``None`` (default): no
            rendering and nothing added to the env.
        keep_checkpoints: iterations whose checkpoint is also kept as
            ``out_dir/checkpoint_ep<N>.pt`` (the model after ``N`` planner
            episodes, e.g. Experiment I's models of several stages from one
            run); not part of what identifies the run.
        refresh: ``None`` (default) or ``{"gate": spec, **planner fields}``:
            graded replanning (:class:`~torchrl_aui.gated.Refresh`). Kept
            rows that the spec's gate would replan are re-optimised by the
            preset's planner with those fields replaced (e.g.
            ``{"gate": "nskip:n=0", "population": 16, "elites": 4,
            "iterations": 1, "keep_elites": 0.75}``); ``metrics.csv`` counts
            them in ``refreshes``, ``refresh_flops``, ``refresh_model_rows``
            and ``refresh_time``. Part of what identifies the run.
        preset_overrides: fields of the preset to replace (``population=50``...).

    Returns:
        A :class:`RunResult` with one metrics row per episode.

    The run holds ``out_dir`` while it writes (:class:`~torchrl_aui.io.FolderLock`):
    a second ``train`` into the same folder is refused at once.

    Raises:
        CheckpointError: on resume, an unreadable checkpoint or one of
            another run.
        torchrl_aui.io.FolderLockedError: another process writes ``out_dir``.
        ValueError: ``preset.task_horizon`` longer than the env's episode
            length (see :class:`~torchrl_aui.tasks.Preset`).
    """
    task, preset, episodes = _resolve(task, preset, episodes, preset_overrides)
    out_dir = Path(out_dir if out_dir is not None else f"runs/{task.name}/seed{seed}")
    with FolderLock(out_dir, "train") as lock:
        return _train(task, preset, episodes, seed, out_dir, resume, gate, refit_window, logger, device, progress,
                      hooks, video, preset_overrides, lock, tuple(keep_checkpoints), refresh)


def _train(task: Task, preset: Preset, episodes: int, seed: int, out_dir: Path, resume: bool, gate, refit_window: int,
           logger, device, progress: bool, hooks, video, preset_overrides: dict, lock: FolderLock,
           keep_checkpoints: tuple[int, ...] = (), refresh: Mapping[str, Any] | None = None) -> RunResult:
    """:func:`train` once it holds ``out_dir``."""
    torch.manual_seed(seed)
    model = make_model(task, preset, device=device)
    planner = make_planner(task, model, preset)
    policy = GatedPlanner(planner, make_gate(gate) if isinstance(gate, str) else gate,
                          refresh=make_refresh(task, model, preset, refresh))
    run = _run_fields(task, preset, seed, policy.gate, device, refit_window)
    if policy.refresh is not None:
        run["refresh"] = {**refresh, "gate": describe_gate(policy.refresh.gate)}
    optimizer = torch.optim.Adam(model.parameters(), lr=preset.lr)
    buffer = ReplayBuffer(storage=LazyTensorStorage(preset.task_horizon * (episodes + 1)), batch_size=preset.batch_size)
    ctx, timer = RunContext(seed), StepTimer()
    record = {"task": task.name, "preset": dataclasses.asdict(preset), "seed": seed, "run": run,
              "overrides": dict(preset_overrides)}
    named = _builtin_hooks(ctx, model, buffer, preset, policy, planner, timer, out_dir, refit_window)
    if video is not None:
        named = _with_video(named, EpisodeVideo(ctx, out_dir / "videos", video, last=episodes))
    named.update(_user_hook_names(hooks, named))
    checkpointing = Checkpointing(out_dir / "checkpoint.pt", ctx, model=model, optimizer=optimizer, buffer=buffer,
                                  gate=policy.gate, record=record, hooks=named, guard=lock.check,
                                  keep=keep_checkpoints)
    _restore(checkpointing, resume, run)
    if ctx.iteration > episodes:
        return RunResult(ctx.rows, model, planner, policy, out_dir)

    trainer = _make_trainer(task, preset, policy, model, optimizer, timer, device, ctx.iteration, episodes,
                            logger=_make_logger(logger, out_dir, f"{task.name}_seed{seed}"), progress=progress,
                            render=video is not None)
    for name, hook in {"checkpoint": checkpointing, **named}.items():
        hook.register(trainer, name)
    (out_dir / "config.json").write_text(json.dumps(
        {"task": task.name, "preset": record["preset"], "seed": seed, "episodes": episodes,
         "gate": run["gate"], **({"refresh": run["refresh"]} if "refresh" in run else {}), "device": run["device"],
         "overrides": record["overrides"], "provenance": provenance()}, indent=2))
    try:
        trainer.train()
    finally:
        trainer.collector.shutdown()
    return RunResult(ctx.rows, model, planner, policy, out_dir)


def make_refresh(task: Task, model, preset: Preset, setting: Mapping[str, Any] | None, *,
                 gate_of: Callable[[str], ReplanGate] = make_gate) -> Refresh | None:
    """The :class:`~torchrl_aui.gated.Refresh` of a ``{"gate": spec, **planner fields}`` setting, or ``None``.

    The refresh planner is ``preset``'s with those fields replaced, over
    ``model``; a spec is turned into its gate by ``gate_of`` (a gate object
    is taken as it is). :func:`train` and the Experiment I jobs read their
    ``refresh`` settings with it.
    """
    if setting is None:
        return None
    if not isinstance(setting, Mapping) or "gate" not in setting:
        raise ValueError(f"refresh must be {{'gate': spec, **planner fields}}, got {setting!r}")
    fields = {k: v for k, v in setting.items() if k != "gate"}
    unknown = sorted(set(fields) - set(PLANNER_FIELDS))
    if unknown:
        raise ValueError(f"refresh: {unknown} are not planner fields; accepted: {', '.join(PLANNER_FIELDS)}")
    gate = setting["gate"]
    return Refresh(make_planner(task, model, preset.replace(**fields)), gate_of(gate) if isinstance(gate, str) else gate)


def _resolve(task: Task | str, preset: Preset | str, episodes: int | None, overrides: dict):
    """``(task, preset, episodes)`` from names and defaults, the preset with ``overrides`` applied."""
    task = get_task(task) if isinstance(task, str) else task
    preset = task.preset(preset) if isinstance(preset, str) else preset
    if overrides:
        preset = preset.replace(**overrides)
    episodes = preset.online_episodes if episodes is None else episodes
    if episodes < 0:
        raise ValueError(f"episodes must be >= 0, got {episodes}")
    return task, preset, episodes


def _builtin_hooks(ctx: RunContext, model, buffer: ReplayBuffer, preset: Preset, policy: GatedPlanner,
                   planner: CEMPlanner, timer: StepTimer, out_dir: Path,
                   refit_window: int) -> dict[str, TrainerHookBase]:
    """The built-in hooks other than :class:`~torchrl_aui.training.Checkpointing`, by name.

    They are registered in this order, after the checkpoint hook; the order
    sets the order of the ops that share a trainer op (see
    :mod:`torchrl_aui.training.hooks`). The checkpoint hook goes first so
    that at ``post_steps_log`` it saves before the metrics are written and
    the next episode is seeded.
    """
    return {
        "model_fit": ModelFit(ctx, model, buffer, preset),
        "gate_refresh": GateRefresh(policy.gate, model, buffer, refit_window),
        "metrics": EpisodeMetrics(ctx, partial(_episode_counters, policy, planner, timer), out_dir),
        "store_transitions": StoreTransitions(buffer),
        "episode_seeding": EpisodeSeeding(ctx),
    }


def _with_video(named: dict[str, TrainerHookBase], hook: EpisodeVideo) -> dict[str, TrainerHookBase]:
    """``named`` with ``hook`` as ``"video"`` right before ``"metrics"``: the time it takes writing counts as log time."""
    out = {}
    for name, other in named.items():
        if name == "metrics":
            out["video"] = hook
        out[name] = other
    return out


def _user_hook_names(hooks: Sequence[TrainerHookBase], taken) -> dict[str, TrainerHookBase]:
    """``hooks`` by class name, with ``_2``, ``_3``... for a name already used.

    Used: an earlier user hook's name, one in ``taken``, ``"checkpoint"``
    and the trainer's ``"optimization_stepper"``.
    """
    named: dict[str, TrainerHookBase] = {}
    for hook in hooks:
        if not isinstance(hook, TrainerHookBase):
            raise TypeError(f"hooks must be torchrl.trainers.TrainerHookBase objects, got {hook!r}")
        base = name = type(hook).__name__
        k = 1
        while name in named or name in taken or name in ("checkpoint", "optimization_stepper"):
            k += 1
            name = f"{base}_{k}"
        named[name] = hook
    return named


def _restore(checkpointing: Checkpointing, resume: bool, run: dict) -> None:
    """With ``resume`` and a checkpoint: checks it is of this ``run`` and restores it; else removes the old records."""
    path = checkpointing.path
    if resume and path.exists():
        ckpt = load_checkpoint(path)
        _check_same_run(path, ckpt, run)
        checkpointing.load_state_dict(ckpt)
    else:
        for name in ("metrics.csv", "decisions.jsonl"):
            (path.parent / name).unlink(missing_ok=True)


def _make_trainer(task: Task, preset: Preset, policy: GatedPlanner, model, optimizer, timer: StepTimer, device,
                  start_iteration: int, episodes: int, *, logger, progress: bool, render: bool = False) -> Trainer:
    """A TorchRL ``Trainer`` over a one-episode-per-batch ``Collector`` for iterations ``start_iteration..episodes``.

    With ``render`` the env is built with ``render_mode="rgb_array"`` (for :class:`EpisodeVideo`).
    """
    env = make_env(task, device=device, **({"render_mode": "rgb_array"} if render else {}))
    check_task_horizon(task, preset, env)
    env = policy.prepare_env(env)
    env.append_transform(timer)
    frames = preset.task_horizon * (episodes + 1 - start_iteration)
    collector = Collector(
        env, policy,
        frames_per_batch=preset.task_horizon,
        total_frames=frames,
        init_random_frames=preset.task_horizon if start_iteration == 0 else 0,
        reset_at_each_iter=True,
    )
    policy.reset_counters()
    trainer = Trainer(
        collector=collector, total_frames=frames, frame_skip=1, optim_steps_per_batch=None,
        loss_module=EnsembleNLLLoss(model), optimizer=optimizer, optimization_stepper=DefaultOptimizationStepper(),
        num_epochs=preset.epochs, logger=logger, clip_grad_norm=False, progress_bar=progress, log_interval=0,
        auto_log_optim_steps=False,
    )
    trainer.collected_frames = 0
    return trainer


def _episode_counters(policy: GatedPlanner, planner: CEMPlanner, timer: StepTimer) -> dict[str, float]:
    """The running totals of :data:`~torchrl_aui.training.hooks.COUNTERS`."""
    c = policy.counters
    return {"plan_time": c["plan_time"], "gate_time": c["gate_time"], "plan_calls": c["plan_calls"],
            "plan_model_rows": c["plan_model_rows"], "gate_model_rows": c["gate_model_rows"],
            "replans": c["replans"], "nonfinite": planner.counters["nonfinite"],
            "nonfinite_particles": planner.counters["nonfinite_particles"], "env_time": timer.seconds,
            "plan_flops": c["plan_flops"], "gate_flops": c["gate_flops"],
            **{k: c.get(k, 0) for k in REFRESH_COUNTERS}}


def _make_logger(kind: str | None, out_dir: Path, name: str):
    if kind in (None, "none"):
        return None
    from torchrl.record.loggers import get_logger

    if kind == "csv":
        return get_logger("csv", logger_name=str(out_dir), experiment_name=name, log_dir=str(out_dir))
    if kind == "tensorboard":
        return get_logger("tensorboard", logger_name="", experiment_name=name, log_dir=str(out_dir / "tensorboard"))
    return get_logger(kind, logger_name="", experiment_name=name)


def _run_fields(task: Task, preset: Preset, seed: int, gate: ReplanGate, device, refit_window: int) -> dict:
    """What defines a run, as plain data: task, seed, gate, device, ``refit_window`` (a refitting gate) and ``preset.<field>``."""
    run = {"task": task.name, "seed": seed, "gate": describe_gate(gate), "device": str(torch.device(device))}
    if gate.refits_on_model_update:
        run["refit_window"] = refit_window
    run.update(_preset_fields(dataclasses.asdict(preset)))
    return run


def _preset_fields(preset: dict) -> dict:
    """``{"preset.<field>": value}`` with tuples as lists, as they read back from a checkpoint."""
    return {f"preset.{k}": list(v) if isinstance(v, tuple) else v for k, v in preset.items()}


def _check_same_run(path: Path, ckpt: dict, run: dict) -> None:
    """Raises one :class:`CheckpointError` listing every field where ``run`` differs from the checkpoint's.

    A checkpoint written before the whole run was recorded has only its
    task, seed and preset checked. A preset field the checkpoint lacks (one
    added to :class:`~torchrl_aui.tasks.Preset` since, e.g. ``planner``)
    counts as the same when the run has that field's default.
    """
    stored = ckpt.get("run")
    if stored is not None and "fsa_window" in stored:  # written before the gate lifecycle was on the base class
        stored = {**stored, "refit_window": stored["fsa_window"]}
        del stored["fsa_window"]
    if stored is None:
        stored = {"task": ckpt.get("task"), "seed": ckpt.get("seed")}
        stored.update(_preset_fields(ckpt.get("preset", {})))
        names = list(stored)
    else:
        names = list(dict.fromkeys([*run, *stored]))
    unset = "(not set)"
    added = _preset_fields({f.name: f.default for f in dataclasses.fields(Preset)
                            if f.default is not dataclasses.MISSING})
    diffs = [(k, stored.get(k, unset), run.get(k, unset)) for k in names if stored.get(k, unset) != run.get(k, unset)
             and not (k not in stored and k in added and run.get(k, unset) == added[k])]
    if diffs:
        lines = "\n".join(f"  {k}: {old!r} in the checkpoint, {new!r} now" for k, old, new in diffs)
        raise CheckpointError(
            f"{path} belongs to another run; resuming would not repeat it. Differences:\n{lines}\n"
            f"Resume with the checkpoint's arguments, or start a new run (another out_dir, or resume=False)."
        )


def load_pretrained(path: str | Path, *, device="cpu"):
    """``(task, preset, model, buffer)`` from a checkpoint written by :func:`train`.

    The model is in eval mode; the buffer is the flat transition tensordict.
    """
    ckpt = load_checkpoint(path)
    task = get_task(ckpt["task"])
    preset = Preset(**ckpt["preset"])
    model = make_model(task, preset, device=device)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: model does not match task {task.name!r}: {err}") from err
    return task, preset, model.eval(), td_from_plain(ckpt["buffer"])
