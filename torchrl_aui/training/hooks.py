"""The TorchRL trainer hooks that :func:`~torchrl_aui.training.train` is assembled from.

One iteration of the trainer collects one episode (iteration 0: a random
one), then fits the model on the whole replay buffer. The built-in hooks
share what they must through constructor arguments and one
:class:`RunContext`. Each registers itself at its default
``torchrl.trainers.Trainer`` ops with ``hook.register(trainer, name)``; hooks
at the same op run in the order they were registered:

* ``setup``, once before the first episode: :class:`EpisodeMetrics` starts
  its clocks, :class:`EpisodeSeeding` seeds the episode.
* ``batch_process``, on the collected episode: :class:`EpisodeMetrics` stops
  the episode clock and reads reward, steps and prediction error;
  :class:`StoreTransitions` adds the transitions to the replay buffer.
* ``pre_optim_steps``, ``pre_epoch``, ``process_optim_batch``: :class:`ModelFit`
  (holdout split, normaliser, bootstrap indices; one bootstrap batch per
  optimiser step).
* ``post_steps``, after the fit: :class:`ModelFit` evaluates the model,
  :class:`GateRefresh` calls the gate's
  :meth:`~torchrl_aui.gates.ReplanGate.on_model_update`,
  :class:`EpisodeMetrics` appends the iteration's row and logs it.
* ``post_steps_log``, last: :class:`Checkpointing` writes the checkpoint,
  :class:`EpisodeMetrics` writes ``metrics.csv``, :class:`EpisodeSeeding`
  moves to the next iteration and seeds its episode.

With ``train(video=...)`` only, :class:`EpisodeVideo` is registered too,
before :class:`EpisodeMetrics`: at ``setup`` it switches its frame capture on
if the first episode is to be recorded, at ``batch_process`` it takes the
episode's frames, and at ``post_steps_log`` it writes the video (the time
counts in the row's ``log_time``) and switches the capture on or off for the
next episode. It draws no random number.

A user hook passed to ``train(hooks=...)`` is registered after these, so at
each op it runs after them. What it does up to ``post_steps`` is in the
iteration's checkpoint (its ``state_dict()``, under ``"hooks"``); at
``post_steps_log`` the checkpoint is written and the next episode seeded
already, so a hook that draws random numbers there makes a resumed run
differ from the uninterrupted one.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.trainers import Trainer, TrainerHookBase

from ..analysis import prediction_errors, step_marks
from ..keys import GATE_REFRESH, GATE_REPLAN
from ..gates import ReplanGate
from ..models.train import BootstrapBatches, evaluate, split_holdout
from ..tasks.task import Preset
from ..viz.video import FrameCapture, log_clip, write_clip
from .checkpoint import CheckpointError, save_checkpoint, td_from_plain, td_to_plain

__all__ = [
    "RunContext", "RunHook", "ModelFit", "StoreTransitions", "EpisodeSeeding", "EpisodeMetrics",
    "Checkpointing", "GateRefresh", "EpisodeVideo", "METRICS", "TRANSITION_KEYS",
]

TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))

METRICS = (
    "iteration", "episode_reward", "steps", "replans", "replan_rate", "pred_error",
    "plan_time", "gate_time", "env_time", "other_time", "train_time", "log_time", "episode_time",
    "iteration_time", "wall_time", "train_nll", "holdout_nll", "train_mse", "holdout_mse",
    "plan_calls", "plan_model_rows", "gate_model_rows", "nonfinite", "nonfinite_particles",
    "plan_flops", "gate_flops", "refreshes", "refresh_model_rows", "refresh_flops", "refresh_time",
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
too. ``plan_model_rows``/``gate_model_rows`` count the ensemble rows the
episode's planning and gate re-projections ran, ``plan_flops``/``gate_flops``
their FLOPs (rows times
:attr:`~torchrl_aui.models.ProbabilisticEnsemble.flops_per_row`): unlike the
times, they compare across machines. With graded replanning
(:class:`~torchrl_aui.gated.Refresh`), ``refreshes`` counts the refreshed
steps and ``refresh_model_rows``/``refresh_flops``/``refresh_time`` their
planning, apart from ``plan_*`` (0 without a refresh)."""

REFRESH_COUNTERS = ("refreshes", "refresh_model_rows", "refresh_flops", "refresh_time")
"""The counters of graded replanning (:class:`~torchrl_aui.gated.Refresh`), 0 when it is off."""

COUNTERS = ("plan_time", "gate_time", "env_time", "plan_calls", "plan_model_rows", "gate_model_rows",
            "replans", "nonfinite", "nonfinite_particles", "plan_flops", "gate_flops", *REFRESH_COUNTERS)
"""The running totals :class:`EpisodeMetrics` reads from its ``counters`` callable; a row holds their increase."""


def _derive_seed(seed: int, iteration: int, stream: int) -> int:
    """The seed of random ``stream`` (0: env, 1: model fit, 2: episode) at ``iteration`` of run ``seed``.

    >>> _derive_seed(0, 1, 2) == _derive_seed(0, 1, 2) != _derive_seed(0, 2, 2)
    True
    """
    return (seed * 1_000_003 + iteration * 7919 + stream) % (2**31 - 1)


@dataclass
class RunContext:
    """What the hooks of one run share.

    Attributes:
        seed: the run seed.
        iteration: the iteration in progress (0: the random episode).
        rows: the metrics rows of the finished iterations.
        fit_metrics: ``train_nll``, ``train_mse``, ``holdout_nll`` and
            ``holdout_mse`` of the last model fit.
    """

    seed: int
    iteration: int = 0
    rows: list[dict] = field(default_factory=list)
    fit_metrics: dict[str, float] = field(default_factory=dict)


class RunHook(TrainerHookBase):
    """A trainer hook whose default ops are listed in :attr:`ops`; without state unless a subclass adds some.

    Attributes:
        ops: ``(trainer op, method name)`` pairs that :meth:`register` registers, in order.

    Examples:
        >>> class CountEpisodes(RunHook):
        ...     ops = (("post_steps", "count"),)
        ...     def __init__(self):
        ...         self.episodes = 0
        ...     def count(self):
        ...         self.episodes += 1
        ...     def state_dict(self):
        ...         return {"episodes": self.episodes}
        ...     def load_state_dict(self, state_dict):
        ...         self.episodes = state_dict["episodes"]
        >>> hook = CountEpisodes()
        >>> hook.count(); hook.state_dict()
        {'episodes': 1}

        ``train(..., hooks=[CountEpisodes()])`` registers it at ``post_steps``
        and keeps its count in the checkpoint.
    """

    ops: tuple[tuple[str, str], ...] = ()

    def register(self, trainer: Trainer, name: str) -> None:
        """Registers the hook as trainer module ``name`` and its methods at their :attr:`ops`."""
        trainer.register_module(name, self)
        for dest, method in self.ops:
            trainer.register_op(dest, getattr(self, method))

    def state_dict(self) -> dict[str, Any]:
        """``{}``: no state of its own."""
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Nothing to restore."""


class StoreTransitions(RunHook):
    """Adds every collected episode's transitions (only ``keys``, flattened) to the replay buffer.

    Not TorchRL's ``ReplayBufferTrainer``: its ``extend`` stores the whole
    batch, plans and gate entries included, while the model learns from the
    transition keys only, and the buffer is saved in every checkpoint.

    Op: ``batch_process``.
    """

    ops = (("batch_process", "extend"),)

    def __init__(self, buffer: ReplayBuffer, keys=TRANSITION_KEYS):
        self.buffer, self.keys = buffer, keys

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        self.buffer.extend(batch.select(*self.keys).reshape(-1))
        return batch


class ModelFit(RunHook):
    """Fits the ensemble on the whole replay buffer after every episode (PETS' ``trainModel``).

    Before the optimiser steps it splits off a holdout
    (``preset.holdout_ratio``), fits the model's input normaliser on the rest
    and draws each member's bootstrap indices; every epoch then yields one
    ``[E, batch_size]`` batch per step until the indices are used up. The
    split and the bootstrap are seeded from ``(ctx.seed, ctx.iteration)``.
    After the steps it evaluates the model on both parts into
    ``ctx.fit_metrics``. The loss and the optimiser step are the trainer's.

    Ops: ``pre_optim_steps``, ``pre_epoch``, ``process_optim_batch``, ``post_steps`` (:meth:`evaluate`).
    """

    ops = (("pre_optim_steps", "pre_optim_steps"), ("pre_epoch", "pre_epoch"),
           ("process_optim_batch", "process_optim_batch"), ("post_steps", "evaluate"))

    def __init__(self, ctx: RunContext, model, buffer: ReplayBuffer, preset: Preset):
        self.ctx, self.model, self.buffer, self.preset = ctx, model, buffer, preset
        self._epoch = None

    def pre_optim_steps(self) -> None:
        torch.manual_seed(_derive_seed(self.ctx.seed, self.ctx.iteration, 1))
        data = self.buffer[: len(self.buffer)]
        self.train_data, self.holdout = split_holdout(data, self.preset.holdout_ratio)
        m = self.model
        m.fit_normaliser(m.features(self.train_data["observation"], self.train_data["action"]))
        m.fit_state_bounds(torch.cat([self.train_data["observation"], self.train_data["next", "observation"]]))
        self.batches = BootstrapBatches(self.train_data.shape[0], m.ensemble_size, self.preset.batch_size)

    def pre_epoch(self, batch):
        self._epoch = self.batches.epoch()
        return batch

    def process_optim_batch(self, batch) -> TensorDictBase:
        """The next bootstrap batch; ``StopIteration`` ends the epoch."""
        return self.train_data[next(self._epoch)]

    def evaluate(self) -> None:
        tr = evaluate(self.model, self.train_data)
        ho = evaluate(self.model, self.holdout)
        self.ctx.fit_metrics = {"train_nll": tr["nll"], "train_mse": tr["mse"],
                                "holdout_nll": ho["nll"], "holdout_mse": ho["mse"]}


class GateRefresh(RunHook):
    """After every model fit, passes the refitted model and the last ``refit_window`` transitions to the gate.

    It calls :meth:`~torchrl_aui.gates.ReplanGate.on_model_update`, a no-op
    for gates that do not learn from the model.

    Op: ``post_steps``.
    """

    ops = (("post_steps", "refresh"),)

    def __init__(self, gate: ReplanGate, model, buffer: ReplayBuffer, refit_window: int):
        self.gate, self.model, self.buffer, self.refit_window = gate, model, buffer, refit_window

    def refresh(self) -> None:
        n = len(self.buffer)
        self.gate.on_model_update(self.model, self.buffer[max(n - self.refit_window, 0): n])


class EpisodeSeeding(RunHook):
    """Seeds each episode's env and torch from ``(ctx.seed, ctx.iteration)``, so that a resumed run repeats itself.

    Ops: ``setup`` (:meth:`seed_episode`), ``post_steps_log``
    (:meth:`next_episode`: the iteration moves on, then its episode is seeded).

    Args:
        ctx: the run context.
        env: the env to seed; ``None``: the trainer's collector env, taken in :meth:`register`.
    """

    ops = (("setup", "seed_episode"), ("post_steps_log", "next_episode"))

    def __init__(self, ctx: RunContext, env=None):
        self.ctx, self.env = ctx, env

    def register(self, trainer: Trainer, name: str) -> None:
        if self.env is None:
            self.env = trainer.collector.env
        super().register(trainer, name)

    def seed_episode(self) -> None:
        self.env.set_seed(_derive_seed(self.ctx.seed, self.ctx.iteration, 0))
        torch.manual_seed(_derive_seed(self.ctx.seed, self.ctx.iteration, 2))

    def next_episode(self, batch=None) -> None:
        self.ctx.iteration += 1
        self.seed_episode()


class EpisodeMetrics(RunHook):
    """One row of :data:`METRICS` per iteration, into ``ctx.rows``, the logger, ``metrics.csv`` and the progress bar.

    The row also keeps ``replanned``, which steps of the episode replanned
    (``"0"``/``"1"`` per step), written to ``decisions.jsonl`` beside
    ``metrics.csv``.

    Ops: ``setup`` (:meth:`start`), ``batch_process`` (:meth:`end_episode`),
    ``post_steps`` (:meth:`record`: the row, logged), ``post_steps_log``
    (:meth:`write`: its final times, the CSV, the progress bar).

    Args:
        ctx: the run context; rows go to ``ctx.rows``, the fit's losses come from ``ctx.fit_metrics``.
        counters: returns the running totals named in :data:`COUNTERS` (the
            policy's, the planner's and the env's step timer); those of
            :data:`REFRESH_COUNTERS` may be left out (0).
        out_dir: where ``metrics.csv`` goes; ``None``: no CSV.
        logger: a TorchRL logger; ``None``: the trainer's, taken in :meth:`register`.
    """

    ops = (("setup", "start"), ("batch_process", "end_episode"), ("post_steps", "record"),
           ("post_steps_log", "write"))

    def __init__(self, ctx: RunContext, counters: Callable[[], Mapping[str, float]],
                 out_dir: str | Path | None = None, logger=None):
        self.ctx, self.counters, self.logger = ctx, counters, logger
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.trainer = None

    def register(self, trainer: Trainer, name: str) -> None:
        self.trainer = trainer
        if self.logger is None:
            self.logger = trainer.logger
        super().register(trainer, name)

    def start(self) -> None:
        """Starts the episode clock and the wall clock (continuing the last row's ``wall_time``).

        On a resume, the last row's clock columns are taken from
        ``metrics.csv`` when it has that iteration: the checkpoint's copy of
        the row was taken before the checkpoint itself was written.
        """
        if self.ctx.rows and self.out_dir is not None:
            _finished_clock(self.out_dir / "metrics.csv", self.ctx.rows[-1])
        now = time.perf_counter()
        self._t0 = now - (self.ctx.rows[-1]["wall_time"] if self.ctx.rows else 0.0)
        self._mark = now
        self._last = self._totals()

    def end_episode(self, batch: TensorDictBase) -> TensorDictBase:
        now = time.perf_counter()
        self._episode_time, self._batch_start = now - self._mark, now
        self._reward = float(batch["next", "reward"].sum())
        self._steps = batch.numel()
        errors = None if self.ctx.iteration == 0 else prediction_errors(batch)
        self._pred_error = float("nan") if errors is None else float(errors[0].mean())
        replanned = batch.get(GATE_REPLAN, None)
        self._replanned = "" if replanned is None else step_marks(replanned)
        refreshed = batch.get(GATE_REFRESH, None)
        self._refreshed = None if refreshed is None else step_marks(refreshed)
        return batch

    def record(self) -> None:
        self._t_log = time.perf_counter()
        c = self._totals()
        d = {k: c[k] - self._last[k] for k in COUNTERS}
        self._last = c
        row = {
            "iteration": self.ctx.iteration, "episode_reward": self._reward, "steps": self._steps,
            "replans": d["replans"], "replan_rate": d["replans"] / self._steps, "pred_error": self._pred_error,
            "plan_time": d["plan_time"], "gate_time": d["gate_time"], "env_time": d["env_time"],
            "other_time": self._episode_time - d["plan_time"] - d["gate_time"] - d["env_time"],
            "train_time": self._t_log - self._batch_start, "episode_time": self._episode_time,
            **{k: d[k] for k in ("plan_calls", "plan_model_rows", "gate_model_rows", "nonfinite",
                                 "nonfinite_particles", "plan_flops", "gate_flops", *REFRESH_COUNTERS)},
            **self.ctx.fit_metrics, "replanned": self._replanned,
        }
        if self._refreshed is not None:
            row["refreshed"] = self._refreshed
        self.ctx.rows.append(row)
        self._finish(row)
        if self.logger is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self.logger.log_scalar(k, v, step=self.ctx.iteration)

    def write(self, batch=None) -> None:
        row = self.ctx.rows[-1]
        self._finish(row)
        if self.out_dir is not None:
            _write_csv(self.out_dir / "metrics.csv", self.ctx.rows)
            _write_decisions(self.out_dir / "decisions.jsonl", self.ctx.rows)
        pbar = getattr(self.trainer, "_pbar", None)
        if pbar is not None:
            pbar.set_postfix_str(f"it {row['iteration']} reward {row['episode_reward']:.1f} "
                                 f"replan {row['replan_rate']:.0%} plan {row['plan_time']:.1f}s")
        self._mark = time.perf_counter()

    def _totals(self) -> dict:
        return {**dict.fromkeys(REFRESH_COUNTERS, 0), **self.counters()}

    def _finish(self, row: dict) -> None:
        """Sets the row's times up to now and NaN for the columns it lacks.

        Called when the row is made and again after the checkpoint is written.
        """
        row["log_time"] = time.perf_counter() - self._t_log
        row["iteration_time"] = row["episode_time"] + row["train_time"] + row["log_time"]
        row["wall_time"] = time.perf_counter() - self._t0
        for k in METRICS:
            row.setdefault(k, float("nan"))


class EpisodeVideo(RunHook):
    """Records chosen episodes of the run as videos, the gate's replans marked (:mod:`torchrl_aui.viz.video`).

    :meth:`register` appends a :class:`~torchrl_aui.viz.video.FrameCapture`,
    switched off, to the env, which must render (``train(video=...)`` builds
    the collector's env with ``render_mode="rgb_array"``). The capture is on
    only during the episodes that :meth:`wants`; after each, its video goes to
    ``directory/iteration<NNN>.<format>`` (:func:`~torchrl_aui.viz.video.write_clip`,
    one file per format) and the path to :attr:`paths`. With ``log_video`` the
    trainer's TorchRL logger gets it too (:func:`~torchrl_aui.viz.video.log_clip`:
    a ``torchrl.record.VideoRecorder``, tag ``"episode"``, step the
    iteration). The random episode (iteration 0) gets no marks.

    Rendering reads the simulator and draws no random number: the episodes,
    the model and the checkpoints are the same with and without the hook.

    Ops: ``setup`` (:meth:`arm`), ``batch_process`` (:meth:`collected`: the
    episode's clip), ``post_steps_log`` (:meth:`save`: writes it, then arms
    the capture for the next iteration).

    Args:
        ctx: the run context (the iteration).
        directory: where the videos go.
        every: an int ``k >= 1``: record the planner iterations ``k``, ``2k``,
            ... and ``last``; or the iterations to record (0: the random one).
        last: the run's last iteration, recorded whatever ``k``; ``None``: none.
        fps: frames per second of the videos (default: the env's ``render_fps``).
        formats: file formats, ``"mp4"``, ``"gif"`` (default
            :func:`~torchrl_aui.viz.video.default_formats`).
        mark_replans: draw the marks of :func:`~torchrl_aui.viz.video.mark_frames`.
        log_video: also send each video to the trainer's logger.
        env: the env to record; ``None``: the trainer's collector env, taken in :meth:`register`.
    """

    ops = (("setup", "arm"), ("batch_process", "collected"), ("post_steps_log", "save"))

    def __init__(self, ctx: RunContext, directory: str | Path, every: int | Iterable[int], *, last: int | None = None,
                 fps: float | None = None, formats: Sequence[str] | None = None, mark_replans: bool = True,
                 log_video: bool = False, env=None):
        if isinstance(every, bool) or (isinstance(every, int) and every < 1):
            raise ValueError(f"video: an int k >= 1 (every k-th planner episode) or a list of iterations, "
                             f"got {every!r}")
        if not isinstance(every, int):
            every = sorted({int(i) for i in every})
            if not every or every[0] < 0:
                raise ValueError(f"video: the iterations to record must be >= 0, at least one, got {every!r}")
        self.ctx, self.directory, self.every, self.last = ctx, Path(directory), every, last
        self.fps, self.formats, self.mark_replans, self.log_video = fps, formats, mark_replans, log_video
        self.env, self.logger = env, None
        self.capture = FrameCapture(enabled=False)
        self.paths: list[Path] = []
        self._clip = self._iteration = None

    def wants(self, iteration: int) -> bool:
        """Whether iteration ``iteration`` is recorded."""
        if isinstance(self.every, int):
            return iteration >= 1 and (iteration % self.every == 0 or iteration == self.last)
        return iteration in self.every

    def register(self, trainer: Trainer, name: str) -> None:
        if self.env is None:
            self.env = trainer.collector.env
        self.env.append_transform(self.capture)
        if self.log_video:
            self.logger = trainer.logger
        super().register(trainer, name)

    def arm(self) -> None:
        """Switches the capture on for iteration ``ctx.iteration`` if it is to be recorded, else off."""
        self.capture.switch(self.wants(self.ctx.iteration))

    def collected(self, batch: TensorDictBase) -> TensorDictBase:
        """Takes the clip of the episode just collected (iteration ``ctx.iteration``), if it was recorded."""
        self._iteration = self.ctx.iteration
        self._clip = self.capture.take() if self.capture.enabled else None
        return batch

    def save(self, batch=None) -> None:
        """Writes the clip taken by :meth:`collected`; switches the capture on or off for the next iteration."""
        clip, iteration = self._clip, self._iteration
        self._clip = None
        if clip is not None:
            if iteration == 0:
                clip = clip.without_decisions()
            self.paths += write_clip(clip, self.directory / f"iteration{iteration:03d}", fps=self.fps,
                                     mark_replans=self.mark_replans, formats=self.formats)
            if self.logger is not None:
                log_clip(self.logger, clip, step=iteration, fps=self.fps, mark_replans=self.mark_replans)
        self.capture.switch(self.wants(iteration + 1 if iteration is not None else self.ctx.iteration))


class Checkpointing(RunHook):
    """Writes the run's checkpoint atomically after every iteration; :meth:`load_state_dict` resumes from one.

    The checkpoint (:meth:`state_dict`) holds ``record`` (what identifies the
    run: ``task``, ``preset``, ``seed``, ``run``, ``overrides``), the finished
    ``iteration``, the ``model``, ``optimizer``, replay ``buffer``, metrics
    ``rows`` and ``gate`` states, and under ``"hooks"`` the
    :meth:`state_dict` of each hook in :attr:`hooks` by name.

    Not ``Trainer.state_dict``: a resume is checked against the run record
    and restored before the trainer is built (its iteration starts from the
    checkpoint's), and the metrics rows and the gate's extra state must come
    back too.

    Op: ``post_steps_log`` (:meth:`save`).

    Args:
        path: the checkpoint file.
        ctx: the run context (iteration and rows).
        model, optimizer, buffer, gate: the parts whose state is saved.
        record: the entries that identify the run, saved as they are.
        hooks: further hooks whose state is saved, by name.
        guard: called before each save; raises to stop a run whose folder
            another process took (:meth:`~torchrl_aui.io.FolderLock.check`).
        keep: iterations whose checkpoint is also written to
            ``checkpoint_ep<iteration>.pt`` beside :attr:`path`.
    """

    ops = (("post_steps_log", "save"),)

    def __init__(self, path: str | Path, ctx: RunContext, *, model, optimizer, buffer: ReplayBuffer,
                 gate: ReplanGate, record: Mapping[str, Any], hooks: Mapping[str, TrainerHookBase] | None = None,
                 guard: Callable[[], None] | None = None, keep: Sequence[int] = ()):
        self.path, self.ctx, self.record = Path(path), ctx, dict(record)
        self.keep = frozenset(int(k) for k in keep)
        self.model, self.optimizer, self.buffer, self.gate = model, optimizer, buffer, gate
        self.hooks = dict(hooks or {})
        self.guard = guard

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint payload at the end of iteration ``ctx.iteration``."""
        return {
            **self.record, "iteration": self.ctx.iteration, "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(), "buffer": td_to_plain(self.buffer[: len(self.buffer)]),
            "rows": self.ctx.rows, "gate": self.gate.state_dict(),
            "hooks": {name: hook.state_dict() for name, hook in self.hooks.items()},
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores a payload of :meth:`state_dict`; ``ctx.iteration`` becomes the next one to run.

        A payload without ``"hooks"`` leaves the hooks as they are, as does
        one without an entry for a hook.

        Raises:
            CheckpointError: the model's parameters do not fit the payload's.
        """
        try:
            self.model.load_state_dict(state_dict["model"])
        except RuntimeError as err:
            raise CheckpointError(
                f"{self.path}: model does not match task {self.record.get('task')!r}: {err}") from err
        self.optimizer.load_state_dict(state_dict["optimizer"])
        if len(self.buffer):
            self.buffer.empty()
        self.buffer.extend(td_from_plain(state_dict["buffer"]))
        self.ctx.rows = list(state_dict["rows"])
        self.gate.load_state_dict(state_dict["gate"])
        self.ctx.iteration = state_dict["iteration"] + 1
        for name, state in state_dict.get("hooks", {}).items():
            if name in self.hooks:
                self.hooks[name].load_state_dict(state)

    def save(self, batch=None) -> None:
        """Writes :meth:`state_dict` to :attr:`path` (a ``post_steps_log`` op: what it returns would be logged)."""
        if self.guard is not None:
            self.guard()
        payload = self.state_dict()
        save_checkpoint(self.path, payload)
        if self.ctx.iteration in self.keep:
            save_checkpoint(self.path.with_name(f"checkpoint_ep{self.ctx.iteration}.pt"), payload)


_CLOCK = ("log_time", "iteration_time", "wall_time")


def _finished_clock(path: Path, row: dict) -> None:
    """Sets ``row``'s :data:`_CLOCK` columns from the last line of ``path`` if that line is ``row``'s iteration."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        last = None
        for last in csv.DictReader(f):
            pass
    if last is not None and last.get("iteration") == str(row["iteration"]):
        row.update({k: float(last[k]) for k in _CLOCK if last.get(k)})


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(METRICS), extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _write_decisions(path: Path, rows: list[dict]) -> None:
    """``decisions.jsonl``: per iteration, which steps replanned (``"0"``/``"1"`` per step; empty for the random one)."""
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps({"iteration": r["iteration"], "replanned": r.get("replanned", ""),
                                       **({"refreshed": r["refreshed"]} if "refreshed" in r else {})}) + "\n"
                           for r in rows))
    tmp.replace(path)
