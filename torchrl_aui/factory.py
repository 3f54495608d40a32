"""Build a task's ensemble and planner from a preset."""
from __future__ import annotations

from .models.ensemble import ProbabilisticEnsemble
from .planners.cem import CEMPlanner
from .planners.icem import ICEMPlanner
from .planners.model_env import EnsembleModelEnv
from .tasks.task import Preset, Task, get_task

__all__ = ["make_model", "make_planner"]


def _resolve(task: Task | str, preset: Preset | str) -> tuple[Task, Preset]:
    task = get_task(task) if isinstance(task, str) else task
    preset = task.preset(preset) if isinstance(preset, str) else preset
    return task, preset


def make_model(task: Task | str, preset: Preset | str = "cpu", *, device=None) -> ProbabilisticEnsemble:
    """The task's PETS ensemble with the preset's sizes."""
    task, preset = _resolve(task, preset)
    return ProbabilisticEnsemble(
        task.obs_dim,
        task.action_dim,
        ensemble_size=preset.ensemble_size,
        hidden=preset.hidden,
        num_layers=preset.num_layers,
        obs_preproc=task.obs_preproc,
        obs_postproc=task.obs_postproc,
        targ_proc=task.targ_proc,
        weight_decays=preset.weight_decays,
        state_margin=preset.state_margin,
        unclamped_dims=preset.unclamped_dims,
        device=device,
    )


def make_planner(
    task: Task | str, model: ProbabilisticEnsemble, preset: Preset | str = "cpu", **overrides
) -> CEMPlanner | ICEMPlanner:
    """The task's planner over ``model`` with the preset's sizes: CEM or iCEM after ``preset.planner``.

    ``overrides`` replace preset fields (``population``, ``particles``,
    ``planner``...).
    """
    task, preset = _resolve(task, preset)
    if overrides:
        preset = preset.replace(**overrides)
    if (model.obs_dim, model.action_dim) != (task.obs_dim, task.action_dim):
        raise ValueError(
            f"model dims (obs {model.obs_dim}, action {model.action_dim}) do not match task "
            f"{task.name!r} (obs {task.obs_dim}, action {task.action_dim})"
        )
    low, high = task.action_bounds()
    env = EnsembleModelEnv(
        model, task.reward_fn, low, high, particles=preset.particles,
        termination_fn=task.termination_fn, device=model.device,
    )
    sizes = (env, preset.plan_horizon, preset.population, preset.elites, preset.iterations, preset.alpha)
    if preset.planner == "icem":
        return ICEMPlanner(*sizes, decay=preset.decay, keep_elites=preset.keep_elites,
                           noise_beta=preset.noise_beta, execute_best=preset.execute_best)
    return CEMPlanner(*sizes)
