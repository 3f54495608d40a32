"""Checkpoints that hold tensors and plain data only, written atomically."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from tensordict import TensorDict, TensorDictBase

from ..io import LoadError, load_file, save_file

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "td_to_plain", "td_from_plain", "buffer_episodes"]

FORMAT = "torchrl_aui.checkpoint"
VERSION = 1


class CheckpointError(LoadError):
    """The file is not a usable torchrl_aui checkpoint (corrupt, foreign or mismatched)."""


def td_to_plain(td: TensorDictBase) -> dict:
    """A nested dict of tensors (safe to load with ``weights_only=True``)."""
    return {"batch_size": list(td.batch_size), "data": td.to_dict()}


def td_from_plain(obj: dict) -> TensorDict:
    return TensorDict(obj["data"], batch_size=obj["batch_size"])


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Writes ``payload`` to ``path`` atomically (temp file + ``os.replace``).

    A crash while writing leaves the previous checkpoint intact.
    """
    return save_file(path, {"format": FORMAT, "version": VERSION, **payload})


def load_checkpoint(path: str | os.PathLike, *, task: str | None = None) -> dict[str, Any]:
    """Loads a checkpoint without executing code from it (through :func:`torchrl_aui.io.load_file`).

    Raises:
        CheckpointError: missing, corrupt, foreign (not written by
            :func:`save_checkpoint`), of another format version, or of another
            task than ``task``.
    """
    path = Path(path)
    payload = load_file(path, what="checkpoint", error=CheckpointError)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchrl_aui checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {payload.get('version')}, expected {VERSION}"
        )
    if task is not None and payload.get("task") != task:
        raise CheckpointError(f"{path} is a checkpoint of task {payload.get('task')!r}, not {task!r}")
    return payload


def buffer_episodes(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> Iterator[tuple[Mapping, TensorDict]]:
    """``(row, transitions)`` for each ``metrics.csv`` row of a run, the real steps the checkpoint's buffer holds.

    The buffer of a :func:`~torchrl_aui.training.train` checkpoint holds the
    transitions of every episode in order, ``row["steps"]`` of each; the walk
    stops at the first row past the buffer (a checkpoint older than the
    metrics).

    Examples:
        >>> import tempfile, torch
        >>> path = Path(tempfile.mkdtemp()) / "checkpoint.pt"
        >>> _ = save_checkpoint(path, {"buffer": td_to_plain(TensorDict({"x": torch.arange(5.0)}, batch_size=[5]))})
        >>> rows = [{"iteration": 0, "steps": 2}, {"iteration": 1, "steps": 3}, {"iteration": 2, "steps": 1}]
        >>> [(row["iteration"], steps["x"].tolist()) for row, steps in buffer_episodes(path, rows)]
        [(0, [0.0, 1.0]), (1, [2.0, 3.0, 4.0])]
    """
    buffer = td_from_plain(load_checkpoint(path)["buffer"])
    start = 0
    for row in rows:
        end = start + int(row["steps"])
        if end > buffer.shape[0]:
            return
        yield row, buffer[start:end]
        start = end
