"""Probabilistic future trust (FUT): does the re-projected future still match the plan's states?"""
from __future__ import annotations

from .projection import KLProjectionGate, _choice

__all__ = ["FUT", "SCALES"]

SCALES = ("model", "mixture")


class FUT(KLProjectionGate):
    """Replans when the re-projected state distributions drift from the plan's (paper, Alg. 5).

    After each executed step the remaining planned actions are rolled out
    from the real state and, over the window, ``KL(p'_s || p*_s)`` of the
    diagonal state Gaussians is summed over state dims and reduced over steps
    (see :class:`~torchrl_aui.gates.ProjectionGate` and
    :class:`~torchrl_aui.gates.KLProjectionGate` for the options). The plan
    is kept iff the score is ``< beta``.

    ``scale`` chooses the variance of both distributions:

    * ``"model"`` (default): the ensemble's own predicted variance of each
      step (``("plan", "obs", "model_scale")``), which does not accumulate
      along the plan; the score then measures how far the re-projected mean
      has moved from the plan's, in units of one-step model noise. It grows
      steeply with plan age, as the paper's β values imply
      (``docs/gates.md``).
    * ``"mixture"``: the particle mixture's total variance
      (``("plan", "obs", "scale")``). The plan's grows along the horizon, the
      one-step re-projection's does not, so the KL grows with plan age even
      when the real state follows the plan: the score is then mostly the age.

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

    def __init__(self, beta: float, lookahead: int, *, scale: str = "model", **options):
        super().__init__(beta, lookahead, **options)
        self.scale = _choice(type(self).__name__, "scale", scale, SCALES)
        self.plan_keys = ("obs_loc", "obs_scale" if scale == "mixture" else "obs_model_scale")
        self.required = ("observation", "plan_action", *self.plan_keys)

    def projected(self, im):
        var = im.obs_var if self.scale == "mixture" else im.obs_model_var
        return im.obs_loc[:, 0], var[:, 0]

    def extra_repr(self) -> str:
        return super().extra_repr() + f", scale={self.scale!r}"
