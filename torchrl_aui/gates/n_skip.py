"""N-Skip: execute a fixed number of planned actions after every replan."""
from __future__ import annotations

import math
import numbers

import torch

from .gate import ReplanGate

__all__ = ["NSkip"]


class NSkip(ReplanGate):
    """Executes ``n`` more planned actions after each replan, then replans.

    ``NSkip(0)`` replans at every step (PETS). With a horizon ``H > n`` a row
    replans exactly every ``n + 1`` steps; with ``H <= n`` the used-up plan
    forces a replan every ``H`` steps. The score is the candidate plan index.

    Args:
        n: actions executed from a plan after the one chosen at the replan.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("plan", "action"): torch.zeros(4, 10, 1),
        ...                  ("plan", "step"): torch.tensor([[0], [1], [2], [3]])}, [4])
        >>> NSkip(2)(td)["gate", "replan"].squeeze(-1).tolist()
        [False, False, True, True]
    """

    threshold_name = "n"
    initial_threshold = 1

    @classmethod
    def label(cls, name, params):
        if "n" not in params:
            return "NSKIP"
        return "Baseline" if params["n"] == 0 else f"NSKIP{params['n']}"

    def __init__(self, n: int):
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise ValueError(f"NSkip: n must be an integer >= 0, got {n!r}")
        super().__init__()
        self.n = int(n)

    def trust(self, td, step):
        return step <= self.n, step.to(torch.get_default_dtype())

    def threshold_from_score(self, score: float) -> int:
        return max(int(math.floor(score)), 0)
