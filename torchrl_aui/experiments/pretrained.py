"""A pre-trained checkpoint as the experiments use it: loaded once per process, and gates that learnt from it."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from tensordict import TensorDictBase

from ..gates import ReplanGate, make_gate
from ..tasks import Preset, Task
from ..training import load_pretrained

__all__ = ["Pretrained", "pretrained", "pretrained_gate"]


@dataclass(frozen=True)
class Pretrained:
    """A checkpoint's task, preset, model (eval mode) and replay buffer.

    As :func:`~torchrl_aui.training.load_pretrained` reads them.
    """

    task: Task
    preset: Preset
    model: Any
    buffer: TensorDictBase

    @property
    def planned(self) -> TensorDictBase:
        """The transitions the planner collected: the buffer without its first (random) episode."""
        return self.buffer[self.preset.task_horizon:]


_LOADED: dict[tuple, Pretrained] = {}


def pretrained(checkpoint: str | os.PathLike, device="cpu") -> Pretrained:
    """The checkpoint's :class:`Pretrained` on ``device`` (model and buffer), loaded once per process and file version.

    The last checkpoint asked for is kept, keyed by its path, modification
    time and device, so a checkpoint rewritten in place is read again.
    """
    path = os.fspath(checkpoint)
    key = (path, os.stat(path).st_mtime_ns if os.path.exists(path) else None, str(device))
    if key not in _LOADED:
        _LOADED.clear()
        task, preset, model, buffer = load_pretrained(path, device=device)
        _LOADED[key] = Pretrained(task, preset, model, buffer.to(device))
    return _LOADED[key]


def pretrained_gate(spec: str | tuple[str, dict], checkpoint: str | os.PathLike, device="cpu") -> ReplanGate:
    """``make_gate(spec)`` after it learnt from the checkpoint's model.

    That is ``gate.on_model_update(model, data)`` with ``data``
    :attr:`Pretrained.planned`, the planner-collected part of the model's
    training data (FSA's step-0 errors; a no-op for a gate that does not
    learn from the model).

    Raises:
        ValueError: the gate refits on the model's data but the checkpoint
            holds only the random first episode.
    """
    loaded = pretrained(checkpoint, device)
    gate = make_gate(spec)
    if gate.refits_on_model_update and loaded.planned.shape[0] == 0:
        raise ValueError(f"gate spec {spec!r} learns from the planner-collected transitions of {checkpoint}, "
                         f"but its buffer holds only the random first episode; train at least one planner episode")
    gate.on_model_update(loaded.model, loaded.planned)
    return gate
