"""Experiments as a library: Experiment I, Experiment II, threshold calibration, the paper's tables.

Each experiment is one call (:func:`run_exp1`, :func:`run_exp2` and
:func:`exp2_report`, :func:`calibrate_gates`) whose jobs run through one
resumable :class:`SweepRunner` (local processes or a Ray cluster). The
``torchrl-aui`` command (:mod:`torchrl_aui.cli`) drives them.

The package exports what a user calls (its ``__all__``). The helpers the
experiments are built from (their job functions, table and figure writers,
the validators of their options, the log schemas) are imported from their
submodules: :mod:`~torchrl_aui.experiments.exp1`,
:mod:`~torchrl_aui.experiments.exp2`,
:mod:`~torchrl_aui.experiments.calibration`,
:mod:`~torchrl_aui.experiments.sweep`,
:mod:`~torchrl_aui.experiments.options`,
:mod:`~torchrl_aui.experiments.pretrained`,
:mod:`~torchrl_aui.experiments.replay`,
:mod:`~torchrl_aui.experiments.paper` and
:mod:`~torchrl_aui.experiments.paper_online`.
"""

from ..moved import moved_names
from .calibration import CalibrationResult, CalibrationTable, calibrate_gates, calibrate_threshold
from .compare import Comparison, compare_gates
from .diagnostics import collect_pets_episodes, open_loop_error
from .exp1 import Exp1Result, run_episode, run_exp1
from .exp2 import Exp2Report, Exp2Result, exp2_report, read_metrics, read_runs, run_exp2
from .paper import PAPER, SWEEPS
from .pretrained import Pretrained, pretrained
from .replay import plan_against_reality
from .sweep import JobError, SweepRunner, run_sweep

__all__ = [
    # does a gate beat the schedule? gates at calibrated rates against N-Skip, paired
    "compare_gates",
    "Comparison",
    # Experiment I: gated episodes on a pre-trained model
    "run_exp1",
    "Exp1Result",
    "run_episode",
    # Experiment II: online training per gate
    "run_exp2",
    "Exp2Result",
    "exp2_report",
    "Exp2Report",
    "read_runs",
    "read_metrics",
    # threshold calibration
    "calibrate_threshold",
    "CalibrationResult",
    "calibrate_gates",
    "CalibrationTable",
    # sweeps
    "SweepRunner",
    "run_sweep",
    "JobError",
    # checkpoints, replay, model diagnostics
    "pretrained",
    "Pretrained",
    "plan_against_reality",
    "collect_pets_episodes",
    "open_loop_error",
    # the paper's numbers
    "PAPER",
    "SWEEPS",
]

# Names this package exported before its __all__ was cut to the public calls: still found here, with a
# DeprecationWarning naming the submodule to import them from.
_MOVED = {
    "calibration": ("CALIBRATION_KEY", "CALIBRATION_SCHEMA", "CHECK_SEED0", "calibrate_job", "calibration_markdown",
                    "read_calibration", "write_calibration"),
    "exp1": ("BURN_IN", "EPISODE_KEY", "EPISODE_SCHEMA", "TABLE_COLUMNS", "episode_jobs", "gate_family", "plan_ages",
             "plot_gate_scores", "plot_reward_vs_replanning", "plot_trajectory_quality", "table_rows",
             "write_figures", "write_table"),
    "exp2": ("DEFAULT_GATES", "EXP2_REPORT_COLUMNS", "RUNS_KEY", "RUNS_SCHEMA", "exp2_job", "exp2_markdown",
             "exp2_table", "plot_exp2"),
    "options": ("PLANNER_FIELDS", "PRESET_FIELDS", "check_gate_list", "check_gate_specs", "check_log_planner",
                "check_planner", "check_seeds", "device_field", "parse_overrides", "parse_planner"),
    "paper": ("PAPER_COLUMNS",),
    "paper_online": ("PAPER_ONLINE", "PAPER_ONLINE_COLUMNS", "paper_online_row"),
    "pretrained": ("pretrained_gate",),
    "replay": ("RngTape", "episode_rollout", "plan_figure_name", "reproject", "score_threshold"),
    "sweep": ("BACKENDS", "KEY_FIELD", "example_job", "job_key"),
}
__getattr__ = moved_names(__name__, _MOVED)
