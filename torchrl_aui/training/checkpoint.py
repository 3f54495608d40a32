"""Checkpoints that hold tensors and plain data only, written atomically."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tensordict import TensorDict, TensorDictBase

from ..io import LoadError, load_file, save_file

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "td_to_plain", "td_from_plain"]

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
