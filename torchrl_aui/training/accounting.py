"""Wall-time accounting of an episode: a transform that times the env's own steps."""
from __future__ import annotations

import time

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

__all__ = ["StepTimer"]


class StepTimer(Transform):
    """Accumulates in :attr:`seconds` the time spent inside the wrapped env's ``step``.

    Append it last: its inverse pass (before the base env steps) starts the
    clock, its forward pass (after the base env and the other transforms)
    stops it. Resets are not counted.
    """

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])
        self.seconds = 0.0
        self._start = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._start = time.perf_counter()
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._start is not None:
            self.seconds += time.perf_counter() - self._start
            self._start = None
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
