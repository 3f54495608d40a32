"""Experiments as a library: Experiment I, Experiment II, threshold calibration, the paper's tables.

Each experiment is one call (:func:`run_exp1`, :func:`run_exp2` and
:func:`exp2_report`, :func:`calibrate_gates`) whose jobs run through one
resumable :class:`SweepRunner` (local processes or a Ray cluster). The
``torchrl-aui`` command (:mod:`torchrl_aui.cli`) drives them.
"""
from .calibration import CalibrationResult, calibrate_threshold
from .sweep import BACKENDS, KEY_FIELD, JobError, SweepRunner, example_job, job_key, run_sweep
from .calibration import (CALIBRATION_KEY, CALIBRATION_SCHEMA, CHECK_SEED0, CalibrationTable, calibrate_gates, calibrate_job,
                          calibration_markdown, read_calibration, write_calibration)
from .exp2 import (DEFAULT_GATES, EXP2_REPORT_COLUMNS, RUNS_KEY, RUNS_SCHEMA, Exp2Report, Exp2Result, exp2_job,
                   exp2_markdown, exp2_report, exp2_table, plot_exp2, read_metrics, read_runs, run_exp2)
from .paper_online import PAPER_ONLINE, PAPER_ONLINE_COLUMNS, paper_online_row
from .exp1 import (BURN_IN, EPISODE_KEY, EPISODE_SCHEMA, TABLE_COLUMNS, Exp1Result, episode_jobs, gate_family, plan_ages, plot_gate_scores,
                   plot_reward_vs_replanning, plot_trajectory_quality, run_episode, run_exp1, table_rows,
                   write_figures, write_table)
from .options import (PLANNER_FIELDS, PRESET_FIELDS, check_gate_list, check_gate_specs, check_log_planner, check_planner,
                      check_seeds, device_field, parse_overrides, parse_planner)
from .pretrained import Pretrained, pretrained, pretrained_gate
from .replay import (RngTape, episode_rollout, plan_against_reality, plan_figure_name, reproject,
                          score_threshold)
from .paper import PAPER, PAPER_COLUMNS, SWEEPS
from .diagnostics import collect_pets_episodes, open_loop_error

__all__ = [
    "collect_pets_episodes",
    "open_loop_error",
    "CalibrationResult",
    "calibrate_threshold",
    "BACKENDS",
    "KEY_FIELD",
    "JobError",
    "SweepRunner",
    "example_job",
    "job_key",
    "run_sweep",
    "CALIBRATION_KEY",
    "CALIBRATION_SCHEMA",
    "CHECK_SEED0",
    "CalibrationTable",
    "calibrate_gates",
    "calibrate_job",
    "calibration_markdown",
    "parse_overrides",
    "check_log_planner",
    "read_calibration",
    "write_calibration",
    "DEFAULT_GATES",
    "EXP2_REPORT_COLUMNS",
    "RUNS_KEY",
    "RUNS_SCHEMA",
    "Exp2Report",
    "Exp2Result",
    "exp2_job",
    "exp2_markdown",
    "exp2_report",
    "exp2_table",
    "plot_exp2",
    "read_runs",
    "read_metrics",
    "run_exp2",
    "PAPER_ONLINE",
    "PAPER_ONLINE_COLUMNS",
    "paper_online_row",
    "EPISODE_KEY",
    "EPISODE_SCHEMA",
    "BURN_IN",
    "PLANNER_FIELDS",
    "TABLE_COLUMNS",
    "Exp1Result",
    "Pretrained",
    "check_planner",
    "episode_jobs",
    "gate_family",
    "parse_planner",
    "PRESET_FIELDS",
    "check_seeds",
    "check_gate_list",
    "check_gate_specs",
    "device_field",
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
    "RngTape",
    "episode_rollout",
    "plan_against_reality",
    "plan_figure_name",
    "reproject",
    "score_threshold",
]
