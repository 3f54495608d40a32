"""Bound Imagined Cost Horizon Omission (BICHO): does the re-projected reward match the plan's?"""
from __future__ import annotations

from .projection import KLProjectionGate

__all__ = ["BICHO"]


class BICHO(KLProjectionGate):
    """Replans when the re-projected reward distributions drift from the plan's (paper, Alg. 6).

    The same re-projection as :class:`~torchrl_aui.gates.FUT`, compared on
    the imagined reward (``("plan", "reward", "loc")`` and
    ``("plan", "reward", "scale")``): ``KL(p'_r || p*_r)`` of univariate
    Gaussians reduced over the window, kept iff ``< beta``. ``align="time"``
    compares the same future instants; ``align="plan_start"`` compares with
    the first rewards of the plan, as Alg. 6 writes it (see
    :class:`~torchrl_aui.gates.ProjectionGate` and
    :class:`~torchrl_aui.gates.KLProjectionGate` for every option).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv
        >>> model = ProbabilisticEnsemble(3, 1, ensemble_size=2, hidden=8, num_layers=1)
        >>> env = EnsembleModelEnv(model, lambda o, a, n: -n.square().sum(-1), -torch.ones(1),
        ...                        torch.ones(1), particles=4)
        >>> planner = CEMPlanner(env, planning_horizon=6, population=8, elites=2, iterations=1)
        >>> td = planner(TensorDict({"observation": torch.zeros(3)}, []))
        >>> td = BICHO(beta=0.0, lookahead=2, planner=planner, align="plan_start")(td)
        >>> td["gate", "replan"]  # beta = 0 never trusts
        tensor([True])
    """

    required = ("observation", "plan_action", "reward_loc", "reward_scale")
    plan_keys = ("reward_loc", "reward_scale")

    def projected(self, im):
        return im.reward_loc[:, 0].unsqueeze(-1), im.reward_var[:, 0].unsqueeze(-1)
