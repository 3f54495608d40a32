"""Experiments as a library: threshold calibration and the sweep runner that every experiment runs its jobs with.

See :mod:`torchrl_aui.experiments.calibration` and :mod:`torchrl_aui.experiments.sweep`.
"""
from .calibration import CalibrationResult, calibrate_threshold
from .sweep import BACKENDS, KEY_FIELD, JobError, SweepRunner, example_job, job_key, run_sweep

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
]
