"""Experiments as a library: the sweep runner that every experiment runs its jobs with.

See :mod:`torchrl_aui.experiments.sweep`.
"""
from .sweep import BACKENDS, KEY_FIELD, JobError, SweepRunner, example_job, job_key, run_sweep

__all__ = ["BACKENDS", "KEY_FIELD", "JobError", "SweepRunner", "example_job", "job_key", "run_sweep"]
