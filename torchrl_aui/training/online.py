"""Online PETS / AUI training (the paper's Algorithm 1 with ``trainModel``) on TorchRL parts.

One :func:`train` function wires a TorchRL ``Collector`` (one episode per
batch, the first one random), a ``ReplayBuffer`` over ``LazyTensorStorage``
and TorchRL's ``Trainer``, whose hooks fit the ensemble for ``epochs``
bootstrap epochs on the whole buffer after every episode.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.trainers import Trainer
from torchrl.trainers.trainers import DefaultOptimizationStepper

from ..analysis import prediction_errors
from ..factory import make_model, make_planner
from ..gated import GatedPlanner
from ..gates import ReplanGate, make_gate
from ..gates.registry import describe_gate
from ..models.train import BootstrapBatches, EnsembleNLLLoss, evaluate, split_holdout
from ..planners.cem import CEMPlanner
from ..tasks.base import Preset, Task, check_task_horizon, get_task, make_env
from .accounting import StepTimer
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint, td_from_plain, td_to_plain

__all__ = ["train", "load_pretrained", "RunResult", "METRICS"]

TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))

METRICS = (
    "iteration", "episode_reward", "steps", "replans", "replan_rate", "pred_error",
    "plan_time", "gate_time", "env_time", "other_time", "train_time", "log_time", "episode_time",
    "iteration_time", "wall_time", "train_nll", "holdout_nll", "train_mse", "holdout_mse",
    "plan_calls", "plan_model_rows", "gate_model_rows", "nonfinite", "nonfinite_particles",
)
"""Columns of ``metrics.csv``: one row per collected episode (iteration 0 is the random one).

Times in seconds: ``plan_time`` (CEM), ``gate_time`` (the gate's decision,
including FUT/BICHO re-projections), ``env_time`` (inside ``env.step``),
``other_time`` (the rest of collection: collector bookkeeping, resets),
``train_time`` (model fitting and evaluation), ``log_time`` (loggers, CSV,
checkpoint). ``episode_time`` = plan + gate + env + other is the collection
time; ``iteration_time`` = episode + train + log. ``nonfinite_particles``
counts the episode's imagined particles whose return was NaN or inf (left
out of their candidates' means) and ``nonfinite`` its candidates without a
finite particle (ranked last), both over every CEM iteration (see
:class:`~torchrl_aui.planners.CEMPlanner`); the TorchRL logger gets them
too."""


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


class _ModelFit:
    """Trainer hooks that fit the ensemble on the whole replay buffer every iteration."""

    def __init__(self, model, buffer: ReplayBuffer, preset: Preset, seed: int):
        self.model, self.buffer, self.preset, self.seed = model, buffer, preset, seed
        self.iteration = 0
        self.metrics: dict[str, float] = {}
        self._epoch = None

    def pre_optim_steps(self):
        torch.manual_seed(_derive_seed(self.seed, self.iteration, 1))
        data = self.buffer[: len(self.buffer)]
        self.train_data, self.holdout = split_holdout(data, self.preset.holdout_ratio)
        m = self.model
        m.fit_normaliser(m.features(self.train_data["observation"], self.train_data["action"]))
        self.batches = BootstrapBatches(self.train_data.shape[0], m.ensemble_size, self.preset.batch_size)

    def pre_epoch(self, batch):
        self._epoch = self.batches.epoch()
        return batch

    def process_optim_batch(self, batch):
        idx = next(self._epoch)  # StopIteration ends the epoch
        return self.train_data[idx]

    def evaluate(self):
        tr = evaluate(self.model, self.train_data)
        ho = evaluate(self.model, self.holdout)
        self.metrics = {"train_nll": tr["nll"], "train_mse": tr["mse"],
                        "holdout_nll": ho["nll"], "holdout_mse": ho["mse"]}


def _derive_seed(seed: int, iteration: int, stream: int) -> int:
    return (seed * 1_000_003 + iteration * 7919 + stream) % (2**31 - 1)


def _episode_counters(policy: GatedPlanner, planner: CEMPlanner) -> dict[str, float]:
    c = policy.counters
    return {"plan_time": c["plan_time"], "gate_time": c["gate_time"], "plan_calls": c["plan_calls"],
            "plan_model_rows": c["plan_model_rows"], "gate_model_rows": c["gate_model_rows"],
            "replans": c["replans"], "nonfinite": planner.counters["nonfinite"],
            "nonfinite_particles": planner.counters["nonfinite_particles"]}


def _make_logger(kind: str | None, out_dir: Path, name: str):
    if kind in (None, "none"):
        return None
    from torchrl.record.loggers import get_logger

    if kind == "csv":
        return get_logger("csv", logger_name=str(out_dir), experiment_name=name, log_dir=str(out_dir))
    if kind == "tensorboard":
        return get_logger("tensorboard", logger_name="", experiment_name=name, log_dir=str(out_dir / "tensorboard"))
    return get_logger(kind, logger_name="", experiment_name=name)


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
    **preset_overrides,
) -> RunResult:
    """Trains PETS (or a gated planner) from scratch, one episode per iteration.

    Iteration 0 collects one random episode; each later iteration first fits
    the ensemble for ``preset.epochs`` epochs on the whole buffer, then
    collects one episode with the planner. After every iteration a
    checkpoint (model, normaliser, optimiser, buffer, metrics, iteration) is
    written atomically to ``out_dir/checkpoint.pt``; ``resume=True`` continues
    from it. Each episode's initial state and planning noise are seeded from
    ``(seed, iteration)``, so a resumed run repeats the uninterrupted one.

    The checkpoint also records what defines the run: the task, every
    preset field (after ``preset_overrides``), the seed, the gate (by
    :func:`~torchrl_aui.gates.registry.describe_gate`: its class and
    hyper-parameters, whether given as a spec or an object), the device and,
    with a gate that refits on model updates (FSA), ``refit_window``. A
    resume that differs in any of them would not repeat the run, so it raises one
    :class:`~torchrl_aui.training.CheckpointError` listing every differing
    field with its checkpoint and its new value. ``episodes`` may differ
    (a resume with more episodes extends the run); ``out_dir``, ``logger``
    and ``progress`` do not define the run.

    Args:
        task, preset: registry names or objects.
        episodes: planner episodes after the random one (default
            ``preset.online_episodes``).
        seed: run seed.
        out_dir: where ``metrics.csv``, the logger's files and the checkpoint go.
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
        preset_overrides: fields of the preset to replace (``population=50``...).

    Returns:
        A :class:`RunResult` with one metrics row per episode.

    Raises:
        CheckpointError: on resume, an unreadable checkpoint or one of
            another run.
        ValueError: ``preset.task_horizon`` longer than the env's episode
            length (see :class:`~torchrl_aui.tasks.Preset`).
    """
    task = get_task(task) if isinstance(task, str) else task
    preset = task.preset(preset) if isinstance(preset, str) else preset
    if preset_overrides:
        preset = preset.replace(**preset_overrides)
    episodes = preset.online_episodes if episodes is None else episodes
    if episodes < 0:
        raise ValueError(f"episodes must be >= 0, got {episodes}")
    out_dir = Path(out_dir if out_dir is not None else f"runs/{task.name}/seed{seed}")
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "checkpoint.pt"

    torch.manual_seed(seed)
    model = make_model(task, preset, device=device)
    planner = make_planner(task, model, preset)
    gate = make_gate(gate) if isinstance(gate, str) else gate
    policy = GatedPlanner(planner, gate)
    run = _run_fields(task, preset, seed, gate, device, refit_window)
    optimizer = torch.optim.Adam(model.parameters(), lr=preset.lr)
    buffer = ReplayBuffer(storage=LazyTensorStorage(preset.task_horizon * (episodes + 1)), batch_size=preset.batch_size)
    rows: list[dict] = []
    start_iteration = 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        _check_same_run(ckpt_path, ckpt, run)
        try:
            model.load_state_dict(ckpt["model"])
        except RuntimeError as err:
            raise CheckpointError(f"{ckpt_path}: model does not match task {task.name!r}: {err}") from err
        optimizer.load_state_dict(ckpt["optimizer"])
        buffer.extend(td_from_plain(ckpt["buffer"]))
        rows = list(ckpt["rows"])
        gate.load_state_dict(ckpt["gate"])
        start_iteration = ckpt["iteration"] + 1
    elif (out_dir / "metrics.csv").exists():
        (out_dir / "metrics.csv").unlink()
    total_iterations = episodes + 1
    if start_iteration >= total_iterations:
        return RunResult(rows, model, planner, policy, out_dir)

    env = make_env(task, device=device)
    check_task_horizon(task, preset, env)
    env = policy.prepare_env(env)
    timer = StepTimer()
    env.append_transform(timer)
    remaining = total_iterations - start_iteration
    random_first = start_iteration == 0
    collector = Collector(
        env, policy,
        frames_per_batch=preset.task_horizon,
        total_frames=preset.task_horizon * remaining,
        init_random_frames=preset.task_horizon if random_first else 0,
        reset_at_each_iter=True,
    )
    policy.reset_counters()
    fit = _ModelFit(model, buffer, preset, seed)
    fit.iteration = start_iteration
    trainer = Trainer(
        collector=collector,
        total_frames=preset.task_horizon * remaining,
        frame_skip=1,
        optim_steps_per_batch=None,
        loss_module=EnsembleNLLLoss(model),
        optimizer=optimizer,
        optimization_stepper=DefaultOptimizationStepper(),
        num_epochs=preset.epochs,
        logger=_make_logger(logger, out_dir, f"{task.name}_seed{seed}"),
        clip_grad_norm=False,
        progress_bar=progress,
        log_interval=0,
        auto_log_optim_steps=False,
    )
    trainer.collected_frames = 0
    clock = {"mark": time.perf_counter(), "t0": time.perf_counter() - (rows[-1]["wall_time"] if rows else 0.0)}
    state: dict = {}
    last = _episode_counters(policy, planner)

    def on_batch(batch):
        now = time.perf_counter()
        state["episode_time"] = now - clock["mark"]
        state["batch_start"] = now
        buffer.extend(batch.select(*TRANSITION_KEYS).reshape(-1))
        state["reward"] = float(batch["next", "reward"].sum())
        state["steps"] = batch.numel()
        errors = None if fit.iteration == 0 else prediction_errors(batch)
        state["pred_error"] = float("nan") if errors is None else float(errors[0].mean())
        return batch

    def finish_row(row, t_log):
        """Times up to now; called before the checkpoint is written and again after it."""
        row["log_time"] = time.perf_counter() - t_log
        row["iteration_time"] = row["episode_time"] + row["train_time"] + row["log_time"]
        row["wall_time"] = time.perf_counter() - clock["t0"]
        for k in METRICS:
            row.setdefault(k, float("nan"))

    def on_post_steps():
        fit.evaluate()
        gate.on_model_update(model, buffer[max(len(buffer) - refit_window, 0): len(buffer)])
        t_log = time.perf_counter()
        c = _episode_counters(policy, planner)
        diff = {k: c[k] - last[k] for k in c}
        last.update(c)
        env_time = timer.seconds - last.get("env", 0.0)
        last["env"] = timer.seconds
        row = {
            "iteration": fit.iteration,
            "episode_reward": state["reward"],
            "steps": state["steps"],
            "replans": diff["replans"],
            "replan_rate": diff["replans"] / state["steps"],
            "pred_error": state["pred_error"],
            "plan_time": diff["plan_time"],
            "gate_time": diff["gate_time"],
            "env_time": env_time,
            "other_time": state["episode_time"] - diff["plan_time"] - diff["gate_time"] - env_time,
            "train_time": t_log - state["batch_start"],
            "episode_time": state["episode_time"],
            "plan_calls": diff["plan_calls"],
            "plan_model_rows": diff["plan_model_rows"],
            "gate_model_rows": diff["gate_model_rows"],
            "nonfinite": diff["nonfinite"],
            "nonfinite_particles": diff["nonfinite_particles"],
            **fit.metrics,
        }
        rows.append(row)
        finish_row(row, t_log)
        if trainer.logger is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    trainer.logger.log_scalar(k, v, step=fit.iteration)
        save_checkpoint(ckpt_path, {
            "task": task.name, "preset": dataclasses.asdict(preset), "seed": seed,
            "iteration": fit.iteration, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "buffer": td_to_plain(buffer[: len(buffer)]), "rows": rows,
            "gate": gate.state_dict(), "run": run, "overrides": dict(preset_overrides),
        })
        finish_row(row, t_log)
        _write_csv(out_dir / "metrics.csv", rows)
        pbar = getattr(trainer, "_pbar", None)
        if pbar is not None:
            pbar.set_postfix_str(f"it {fit.iteration} reward {row['episode_reward']:.1f} "
                                 f"replan {row['replan_rate']:.0%} plan {row['plan_time']:.1f}s")
        fit.iteration += 1
        seed_episode()

    def seed_episode():
        collector.env.set_seed(_derive_seed(seed, fit.iteration, 0))
        torch.manual_seed(_derive_seed(seed, fit.iteration, 2))
        clock["mark"] = time.perf_counter()

    trainer.register_op("setup", seed_episode)
    trainer.register_op("batch_process", on_batch)
    trainer.register_op("pre_optim_steps", fit.pre_optim_steps)
    trainer.register_op("pre_epoch", fit.pre_epoch)
    trainer.register_op("process_optim_batch", fit.process_optim_batch)
    trainer.register_op("post_steps", on_post_steps)
    (out_dir / "config.json").write_text(json.dumps(
        {"task": task.name, "preset": dataclasses.asdict(preset), "seed": seed, "episodes": episodes,
         "gate": run["gate"], "device": run["device"], "overrides": dict(preset_overrides)}, indent=2))
    try:
        trainer.train()
    finally:
        collector.shutdown()
    return RunResult(rows, model, planner, policy, out_dir)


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
    task, seed and preset checked.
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
    diffs = [(k, stored.get(k, unset), run.get(k, unset)) for k in names if stored.get(k, unset) != run.get(k, unset)]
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
    preset = Preset(**{**ckpt["preset"], "weight_decays": tuple(ckpt["preset"]["weight_decays"])})
    model = make_model(task, preset, device=device)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: model does not match task {task.name!r}: {err}") from err
    return task, preset, model.eval(), td_from_plain(ckpt["buffer"])


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(METRICS))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)
