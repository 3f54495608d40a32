"""Experiments as a library: threshold calibration and the sweep runner that every experiment runs its jobs with.

See :mod:`torchrl_aui.experiments.calibration` and :mod:`torchrl_aui.experiments.sweep`.
"""
from .calibration import CalibrationResult, calibrate_threshold
from .sweep import BACKENDS, KEY_FIELD, JobError, SweepRunner, example_job, job_key, run_sweep
from .exp1 import (EPISODE_KEY, PLANNER_FIELDS, TABLE_COLUMNS, Exp1Result, Pretrained, check_planner, episode_jobs,
                   gate_family, parse_planner, plan_ages, plot_gate_scores, plot_reward_vs_replanning,
                   plot_trajectory_quality, pretrained, pretrained_gate, run_episode, run_exp1, table_rows,
                   write_figures, write_table)
from .paper import PAPER, PAPER_COLUMNS, SWEEPS

__all__ = [
    "CalibrationResult",
    "calibrate_threshold",
    "BACKENDS",
    "KEY_FIELD",
    "JobError",
    "SweepRunner",
    "example_job",
    "job_key",
    "run_sweep",
    "EPISODE_KEY",
    "PLANNER_FIELDS",
    "TABLE_COLUMNS",
    "Exp1Result",
    "Pretrained",
    "check_planner",
    "episode_jobs",
    "gate_family",
    "parse_planner",
    "plan_ages",
    "plot_gate_scores",
    "plot_reward_vs_replanning",
    "plot_trajectory_quality",
    "pretrained",
    "pretrained_gate",
    "run_episode",
    "run_exp1",
    "table_rows",
    "write_figures",
    "write_table",
    "PAPER",
    "PAPER_COLUMNS",
    "SWEEPS",
]
