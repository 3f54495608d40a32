"""Plan against reality for Experiment I: re-run one episode, recompute its gate's re-projections, draw it.

:func:`plan_against_reality` repeats the Experiment I episode of a (checkpoint,
gate spec, seed) job exactly as :func:`~torchrl_aui.experiments.run_episode`
runs it (same model, planner sizes, gate learnt through
:func:`~torchrl_aui.experiments.pretrained.pretrained_gate`, env seed ``10000 + seed``,
torch seeded by ``seed``, one torch thread), so it earns the same reward, and
returns the rollout with the figure of
:func:`torchrl_aui.viz.plans.plot_plan_against_reality`.

The projection gates (FUT, BICHO, ReturnGap) do not write their
re-projections to the tensordict. :func:`reproject` recomputes them after the
episode from the gate and the plans the rollout holds, at the steps where the
gate was consulted, and writes them under the optional
``("gate", "projection", ...)`` keys (:data:`~torchrl_aui.viz.plans.PROJECTION_KEYS`).
It draws the projection's particles afresh unless it is given the torch RNG
state of each step, which :class:`RngTape` records during the episode (a
forward pre-hook on the :class:`~torchrl_aui.gated.GatedPlanner`; it neither
draws random numbers nor changes what the gate computes). With those states
the recomputed projection is the one the gate compared against, and the
recomputed score equals the stored ``("gate", "score")``.

Example::

    from torchrl_aui.experiments import plan_against_reality

    td, fig = plan_against_reality("runs/pets_cartpole/seed0/checkpoint.pt", "fut:beta=4,lookahead=1", 0,
                                   planner={"population": 200, "elites": 20, "iterations": 5, "particles": 10},
                                   out="figures")
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDictBase

from .. import keys as K
from ..factory import make_planner
from ..gated import GatedPlanner
from ..gates import gate_label
from ..gates.gate import gather_steps
from ..viz.plans import (PROJECTION_OBS_LOC, PROJECTION_OBS_MODEL_SCALE, PROJECTION_OBS_SCALE,
                           PROJECTION_REWARD_LOC, PROJECTION_REWARD_SCALE, PROJECTION_SCORE, PROJECTION_STEP,
                           default_dims, plot_plan_against_reality)
from ..tasks import make_env
from .exp1 import ENV_SEED_OFFSET, make_refresh
from .options import check_planner
from ..training.checkpoint import load_checkpoint
from .pretrained import pretrained, pretrained_gate

__all__ = ["RngTape", "reproject", "episode_rollout", "plan_against_reality", "plan_figure_name", "score_threshold"]


class RngTape:
    """Records the torch RNG state before every call of ``module`` (a GatedPlanner: before its gate decides).

    ``states[t]`` is the CPU generator's state at step ``t`` of a rollout
    (with the CUDA generators' when CUDA is initialised). Use as a context
    manager, or call :meth:`close` to remove the hook.
    """

    def __init__(self, module: torch.nn.Module):
        self.states: list = []
        self._handle = module.register_forward_pre_hook(self._record)

    def _record(self, module, args) -> None:
        cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None
        self.states.append((torch.get_rng_state(), cuda))

    def close(self) -> None:
        self._handle.remove()

    def __enter__(self) -> "RngTape":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _set_rng(state) -> None:
    cpu, cuda = state if isinstance(state, tuple) else (state, None)
    torch.set_rng_state(cpu)
    if cuda is not None:
        torch.cuda.set_rng_state_all(cuda)


@torch.no_grad()
def reproject(rollout: TensorDictBase, gate, *, rng_states: Sequence | None = None, seed: int = 0) -> TensorDictBase:
    """Writes the re-projections ``gate`` compared the plan with at each judged step of ``rollout`` (in place).

    At a step ``t`` where the gate was consulted (``("gate", "score")`` not
    NaN) the judged plan is the one the rollout holds at ``t - 1``, its
    candidate index ``i = plan.step[t - 1] + 1``, and the real state
    ``observation[t]``. The remaining actions over the gate's window (as
    :class:`~torchrl_aui.gates.ProjectionGate` chooses it) are re-projected
    through ``gate.project`` and the gate's score recomputed with
    ``gate.trust``. Written: :data:`~torchrl_aui.viz.plans.PROJECTION_KEYS`,
    padded with NaN to ``min(lookahead, H)`` steps (``step`` -1 where not
    judged).

    The gate's counters are left as they were; the caller's RNG is not
    advanced (``torch.random.fork_rng``).

    Args:
        rollout: one episode ``[T]`` of a :class:`~torchrl_aui.gated.GatedPlanner` with ``gate``.
        gate: the projection gate that ran it, bound to its planner.
        rng_states: :attr:`RngTape.states` of that episode: replays the
            particles the gate drew (exact). Without them the particles are
            drawn afresh from ``seed``.
        seed: the seed of the fresh draws.

    Raises:
        TypeError: ``gate`` does not re-project (N-Skip, FSA, CB).
        ValueError: ``rollout`` is not ``[T]``, or ``rng_states`` does not have ``T`` entries.
        KeyError: a key the gate reads is missing.
    """
    if not callable(getattr(gate, "project", None)) or not callable(getattr(gate, "window_length", None)):
        raise TypeError(f"{type(gate).__name__} does not re-project the plan (only projection gates do: FUT, BICHO, "
                        f"ReturnGap); there is nothing to recompute")
    if len(rollout.batch_size) != 1:
        raise ValueError(f"reproject needs one episode [T], got batch {tuple(rollout.batch_size)}")
    T = rollout.batch_size[0]
    if rng_states is not None and len(rng_states) != T:
        raise ValueError(f"rng_states has {len(rng_states)} entries for a rollout of {T} steps")
    keys = gate.keys
    for name in ("observation", "plan_action", "plan_step", "score", *gate.required):
        if rollout.get(keys[name], None) is None:
            raise KeyError(f"reproject: the rollout has no {keys[name]!r} ({name!r}), which {type(gate).__name__} reads")
    score = rollout.get(keys["score"]).reshape(T)
    stored = rollout.get(keys["plan_step"]).reshape(T).long()
    obs = rollout.get(keys["observation"]).reshape(T, -1)
    plan = rollout.get(keys["plan_action"])
    H, O = plan.shape[-2], obs.shape[-1]
    L = min(gate.lookahead, H)
    out = {PROJECTION_STEP: torch.full((T, 1), -1, dtype=torch.long),
           PROJECTION_OBS_LOC: torch.full((T, L, O), float("nan")),
           PROJECTION_OBS_SCALE: torch.full((T, L, O), float("nan")),
           PROJECTION_OBS_MODEL_SCALE: torch.full((T, L, O), float("nan")),
           PROJECTION_REWARD_LOC: torch.full((T, L, 1), float("nan")),
           PROJECTION_REWARD_SCALE: torch.full((T, L, 1), float("nan")),
           PROJECTION_SCORE: torch.full((T, 1), float("nan"))}
    reads = [keys[n] for n in gate.required if n != "observation"] + list(gate.primer_specs())
    counters = dict(gate.counters)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for t in (~torch.isnan(score)).nonzero().squeeze(-1).tolist():
                if t == 0:
                    continue  # the first step is a reset: never judged
                step = stored[t - 1:t] + 1
                sub = rollout[t - 1:t].select(*reads, strict=False).clone()
                sub.set(keys["observation"], obs[t:t + 1])
                if rng_states is not None:
                    _set_rng(rng_states[t])
                _, value = gate.trust(sub, step)
                length = int(gate.window_length(step, H))
                future = (step.unsqueeze(-1) + torch.arange(length)).clamp(max=H - 1)
                if rng_states is not None:
                    _set_rng(rng_states[t])
                im = gate.project(obs[t:t + 1].float(), gather_steps(plan[t - 1:t], future))
                out[PROJECTION_STEP][t] = step
                out[PROJECTION_OBS_LOC][t, :length] = im.obs_loc[0, 0].float()
                out[PROJECTION_OBS_SCALE][t, :length] = im.obs_var[0, 0].float().sqrt()
                out[PROJECTION_OBS_MODEL_SCALE][t, :length] = im.obs_model_var[0, 0].float().sqrt()
                out[PROJECTION_REWARD_LOC][t, :length, 0] = im.reward_loc[0, 0].float()
                out[PROJECTION_REWARD_SCALE][t, :length, 0] = im.reward_var[0, 0].float().sqrt()
                out[PROJECTION_SCORE][t] = value.float()
    finally:
        gate.counters = counters
    for key, value in out.items():
        rollout.set(key, value)
    return rollout


def episode_rollout(checkpoint: str | os.PathLike, spec: str, seed: int, *,
                    planner: Mapping[str, Any] | None = None,
                    refresh: Mapping[str, Any] | None = None) -> tuple[TensorDictBase, GatedPlanner, RngTape]:
    """The rollout of the Experiment I episode ``(checkpoint, spec, seed)``, as :func:`run_episode` runs it.

    ``refresh`` is a job's ``{"gate": spec, **planner overrides}`` setting (graded replanning, see
    :func:`~torchrl_aui.experiments.run_episode`).

    Returns ``(td, policy, tape)``: the rollout ``[T]``, the gated planner
    that ran it (its gate under ``policy.gate``, its counters) and the
    :class:`RngTape` of the episode. Sets torch to one thread, as
    :func:`run_episode` does.
    """
    torch.set_num_threads(1)
    planner_cfg = check_planner(planner)
    loaded = pretrained(checkpoint)
    preset = loaded.preset.replace(**planner_cfg)
    policy = GatedPlanner(make_planner(loaded.task, loaded.model, preset), pretrained_gate(spec, checkpoint),
                          refresh=make_refresh(refresh, loaded, preset, checkpoint, "cpu"))
    env = policy.prepare_env(make_env(loaded.task))
    env.set_seed(ENV_SEED_OFFSET + seed)
    torch.manual_seed(seed)
    with RngTape(policy) as tape:
        td = env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
    env.close()
    return td, policy, tape


def score_threshold(gate) -> float | None:
    """The gate's threshold where it is in its score's units (N-Skip's ``n``, FUT's ``beta``), else None (FSA's ``c``).

    Examples:
        >>> from torchrl_aui.gates import make_gate
        >>> score_threshold(make_gate("fut:beta=4,lookahead=1")), score_threshold(make_gate("nskip:n=3"))
        (4.0, 3.0)
    """
    try:
        threshold = float(gate.threshold)
        return threshold if math.isclose(float(gate.threshold_from_score(threshold)), threshold) else None
    except Exception:  # a gate whose threshold or score mapping is not defined yet
        return None


def plan_figure_name(spec: str, seed: int, xlim: tuple[float, float] | None = None) -> str:
    """The file name of a figure: ``"fut_beta4_lookahead1_seed0.png"`` for ``("fut:beta=4,lookahead=1", 0)``.

    Examples:
        >>> plan_figure_name("bicho:beta=64,lookahead=20", 3)
        'bicho_beta64_lookahead20_seed3.png'
        >>> plan_figure_name("baseline", 0, xlim=(0, 60))
        'baseline_seed0_steps0-60.png'
    """
    steps = f"_steps{xlim[0]:g}-{xlim[1]:g}" if xlim is not None else ""
    return re.sub(r"[^A-Za-z0-9.]+", "_", spec.replace("=", "")).strip("_") + f"_seed{seed}{steps}.png"


def model_name(checkpoint: str | os.PathLike) -> str:
    """What a checkpoint's model is, for a figure's title: its task, training episodes and seed (not its path)."""
    ckpt = load_checkpoint(checkpoint)
    return f"{ckpt['task']} after {ckpt['iteration']} planner episodes, training seed {ckpt['seed']}"


def plan_against_reality(checkpoint: str | os.PathLike, spec: str, seed: int, *,
                         planner: Mapping[str, Any] | None = None, refresh: Mapping[str, Any] | None = None,
                         out: str | os.PathLike | None = None,
                         dims: Sequence[int] | Sequence[tuple[int, str]] | None = None,
                         dim_names: Sequence[str] | None = None, reprojections: bool = True,
                         xlim: tuple[float, float] | None = None):
    """Re-runs one Experiment I episode and draws its plans against reality.

    Args:
        checkpoint: a checkpoint of :func:`~torchrl_aui.training.train`.
        spec: the gate spec (``"baseline"``, ``"nskip:n=3"``, ``"fut:beta=4,lookahead=1"``...).
        seed: the episode seed (env seed ``10000 + seed``).
        planner: planner-size overrides (:data:`~torchrl_aui.experiments.options.PLANNER_FIELDS`).
        refresh: graded replanning, ``{"gate": spec, **planner overrides}``
            (as a job of :func:`~torchrl_aui.experiments.run_episode`); its
            refreshed steps start new plans, marked on the figure.
        out: a folder (the figure is saved there as :func:`plan_figure_name`
            names it) or a ``.png`` path; None: not saved.
        dims, dim_names: the state dims drawn; default the task's
            (:data:`~torchrl_aui.viz.plans.TASK_DIMS`) or the first two.
        reprojections: recompute and draw a projection gate's re-projections
            (:func:`reproject`, replayed exactly).
        xlim: the time range shown.

    Returns:
        ``(td, figure)``: the rollout ``[T]`` (with the projection keys of a
        projection gate) and the :class:`matplotlib.figure.Figure`. Its
        ``td["next", "reward"].sum()`` is :func:`run_episode`'s reward for
        the same job.
    """
    td, policy, tape = episode_rollout(checkpoint, spec, seed, planner=planner, refresh=refresh)
    gate = policy.gate
    if reprojections and getattr(gate, "needs_planner", False):
        reproject(td, gate, rng_states=tape.states)
    loaded = pretrained(checkpoint)
    T = td.batch_size[0]
    replans = int(td[K.GATE_REPLAN].sum())
    sizes = ", ".join(f"{k} {v}" for k, v in check_planner(planner).items()) or "preset planner"
    refreshed = ""
    if refresh is not None:
        cheap = ", ".join(f"{k} {v}" for k, v in refresh.items() if k != "gate")
        refreshed = (f", {int(td[K.GATE_REFRESH].sum())} refreshes (gate {refresh['gate']}"
                     f"{'; ' + cheap if cheap else ''})")
    title = (f"{gate_label(spec)} on {loaded.task.name}, seed {seed}: reward {float(td['next', 'reward'].sum()):.1f}, "
             f"{replans} replans in {T} steps ({100 * replans / T:.0f} %){refreshed}\ngate {spec}; planner: {sizes}\n"
             f"model: {model_name(checkpoint)}")
    if dims is None:
        dims = default_dims(loaded.task.name, td[K.OBSERVATION].shape[-1])
    threshold = score_threshold(gate)
    path = None
    if out is not None:
        path = Path(out) if str(out).lower().endswith(".png") else Path(out) / plan_figure_name(spec, seed, xlim)
    fig = plot_plan_against_reality(td, dims=dims, dim_names=dim_names, path=path, title=title,
                                    threshold=threshold, xlim=xlim)
    return td, fig
