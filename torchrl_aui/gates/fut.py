"""Probabilistic future trust (FUT): does the re-projected future still match the plan's states?"""
from __future__ import annotations

from .base import gather_steps
from .projection import ProjectionGate

__all__ = ["FUT"]


class FUT(ProjectionGate):
    """Replans when the re-projected state distributions drift from the plan's (paper, Alg. 5).

    After each executed step the remaining planned actions are rolled out
    from the real state and, over ``min(lookahead, remaining)`` steps,
    ``KL(p'_s || p*_s)`` of the diagonal state Gaussians is summed over state
    dims and reduced over steps (see :class:`ProjectionGate` for ``reduce``,
    ``align`` and the variance floor). The plan is kept iff it is ``< beta``.
    Reads ``("plan", "obs", "loc")`` and ``("plan", "obs", "scale")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv
        >>> model = ProbabilisticEnsemble(3, 1, ensemble_size=2, hidden=8, num_layers=1)
        >>> env = EnsembleModelEnv(model, lambda o, a, n: -n.square().sum(-1), -torch.ones(1),
        ...                        torch.ones(1), particles=4)
        >>> planner = CEMPlanner(env, planning_horizon=6, population=8, elites=2, iterations=1)
        >>> td = planner(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
        >>> gate = FUT(beta=1e3, lookahead=3, planner=planner)
        >>> td = gate(td)
        >>> td["gate", "replan"].shape, td["gate", "score"].shape
        (torch.Size([2, 1]), torch.Size([2, 1]))
    """

    required = ("observation", "plan_action", "obs_loc", "obs_scale")

    def distributions(self, td, im, ref):
        q_loc = gather_steps(td.get(self.keys["obs_loc"]), ref)
        q_scale = gather_steps(td.get(self.keys["obs_scale"]), ref)
        return im.obs_loc[:, 0], im.obs_var[:, 0], q_loc, q_scale
