"""Job functions for tests/test_sweep.py, importable by spawned workers (pytest puts tests/ on sys.path)."""
from __future__ import annotations

import os
import random
import signal
from pathlib import Path

KILL_SEED = 2

REGISTERED: dict[str, float] = {}
"""Filled by importing ``sweep_plugin`` (a stand-in for a module that registers a task or a gate)."""


def record_call(job: dict) -> dict:
    """A value seeded by the job alone; appends ``"<setting> <seed> <pid>"`` to ``job["calls"]``."""
    with open(job["calls"], "a") as f:
        f.write(f"{job['setting']} {job['seed']} {os.getpid()}\n")
    value = random.Random(f"{job['setting']}/{job['seed']}").random()
    return {"setting": job["setting"], "seed": job["seed"], "value": value}


def kill_on_seed(job: dict) -> dict:
    """:func:`record_call`, but the process is killed (SIGKILL) on seed :data:`KILL_SEED`."""
    if job["seed"] == KILL_SEED:
        os.kill(os.getpid(), signal.SIGKILL)
    return record_call(job)


def kill_once_on_seed(job: dict) -> dict:
    """:func:`record_call`, but the first process to run seed :data:`KILL_SEED` is killed (SIGKILL) mid-job.

    A marker file beside ``job["calls"]`` remembers the kill, so the job's retry completes.
    """
    marker = Path(job["calls"]).with_suffix(".killed")
    if job["seed"] == KILL_SEED and not marker.exists():
        marker.write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return record_call(job)


def fail_on_seed(job: dict) -> dict:
    """:func:`record_call`, but raises on seed :data:`KILL_SEED`."""
    if job["seed"] == KILL_SEED:
        raise RuntimeError(f"seed {job['seed']} fails")
    return record_call(job)


def uses_the_plugin(job: dict) -> dict:
    """Fails unless ``sweep_plugin`` was imported in this process."""
    return {"seed": job["seed"], "value": REGISTERED["plugin"], "pid": os.getpid()}


def returns_a_set(job: dict) -> dict:
    return {"seed": job["seed"], "value": {1, 2}}


def calls(path: str | os.PathLike) -> list[tuple[str, int, int]]:
    """The ``(setting, seed, pid)`` of every call recorded in ``path``."""
    path = Path(path)
    if not path.exists():
        return []
    return [(s, int(seed), int(pid)) for s, seed, pid in (line.split() for line in path.read_text().splitlines())]
