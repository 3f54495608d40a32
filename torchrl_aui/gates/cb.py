"""Confidence Bounds (CB): is the state reached inside the imagined confidence box?"""
from __future__ import annotations

import torch

from .gate import ReplanGate, check_nonnegative, level_label

__all__ = ["CB"]


class CB(ReplanGate):
    """Trusts the plan while ``mu - c sigma <= s <= mu + c sigma`` in every state dim.

    ``mu`` and ``sigma`` are ``("plan", "obs", "loc")`` and
    ``("plan", "obs", "scale")`` at the step just executed, ``s`` the
    observation reached (paper, Alg. 4). The bound is inclusive and uses the
    total std; ``set_keys(obs_scale=("plan", "obs", "epistemic"))`` bounds by
    one kind of uncertainty only. The score is the smallest ``c`` that would
    trust the row, ``max_d |s_d - mu_d| / sigma_d`` (``0/0`` counts as 0).

    Args:
        c: the bound's width in standard deviations, ``>= 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({
        ...     "observation": torch.tensor([[1.0, 0.0], [1.5, 0.0]]),
        ...     ("plan", "action"): torch.zeros(2, 3, 1),
        ...     ("plan", "obs", "loc"): torch.zeros(2, 3, 2),
        ...     ("plan", "obs", "scale"): torch.full((2, 3, 2), 0.5),
        ...     ("plan", "step"): torch.zeros(2, 1, dtype=torch.long),
        ... }, [2])
        >>> td = CB(2.0)(td)
        >>> td["gate", "replan"].squeeze(-1).tolist(), td["gate", "score"].squeeze(-1).tolist()
        ([False, True], [2.0, 3.0])
    """

    required = ("observation", "obs_loc", "obs_scale")
    threshold_name = "c"
    initial_threshold = 0.5

    @classmethod
    def label(cls, name, params):
        return level_label(name, params)

    def __init__(self, c: float):
        super().__init__()
        self.c = check_nonnegative("c", c, "CB")

    def trust(self, td, step):
        obs = td.get(self.keys["observation"])
        loc = self.executed(td, "obs_loc", step).to(obs)
        scale = self.executed(td, "obs_scale", step).to(obs)
        dev = (obs - loc).abs()
        inside = (dev <= self.c * scale).all(-1)
        z = torch.where(dev == 0, torch.zeros_like(dev), dev / scale)
        return inside, z.amax(-1)
