"""Spread: trust the plan while its own imagined future stays certain."""
from __future__ import annotations

from .gate import ReplanGate, check_nonnegative, level_label

__all__ = ["Spread"]

UNCERTAINTIES = {"total": "obs_scale", "epistemic": "obs_epistemic", "model": "obs_model_scale"}


class Spread(ReplanGate):
    """Trusts the plan while the particles' spread at the next step is at most ``tau``.

    The score is the Euclidean norm of the imagined std (``uncertainty``) of
    the state that the *next* action, ``plan.action[step]``, was imagined to
    lead to: by default ``||plan.obs.scale[step]||``. It reads nothing that
    happened after the plan was made, so each plan's length is fixed when it
    is planned: long where the imagined particles agree, short where they
    fan out. This gate is not in the paper. It was designed here from FSA's
    Cartpole failures at low replanning rates (swing-up plans kept too long,
    see ``docs/results.md``), on the guess that the particles fan out most
    where a kept plan fails.

    Args:
        tau: the largest spread trusted, in state units, ``>= 0``.
        uncertainty: which std is the spread (each is a ``("plan", "obs", ...)``
            entry the planner writes): ``"total"`` (``scale``, the particles'
            std, which accumulates over the horizon), ``"epistemic"`` (the std
            of the members' means: where the ensemble disagrees) or
            ``"model"`` (``model_scale``, the ensemble's own one-step std at
            that step, which does not accumulate).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({
        ...     ("plan", "action"): torch.zeros(2, 3, 1),
        ...     ("plan", "obs", "scale"): torch.tensor([[[0.1, 0.0], [0.3, 0.4], [1.0, 1.0]]]).expand(2, 3, 2),
        ...     ("plan", "step"): torch.tensor([[0], [1]]),
        ... }, [2])
        >>> td = Spread(0.5)(td)
        >>> td["gate", "replan"].squeeze(-1).tolist(), td["gate", "score"].squeeze(-1).tolist()
        ([False, True], [0.5, 1.4142135381698608])
    """

    required = ("obs_scale",)
    threshold_name = "tau"
    initial_threshold = 0.1

    @classmethod
    def label(cls, name, params):
        return level_label(name, params, "tau", "g")

    def __init__(self, tau: float, uncertainty: str = "total"):
        super().__init__()
        if uncertainty not in UNCERTAINTIES:
            raise ValueError(f"Spread: uncertainty must be one of {sorted(UNCERTAINTIES)}, got {uncertainty!r}")
        self.tau = check_nonnegative("tau", tau, "Spread")
        self.uncertainty = uncertainty
        self.required = (UNCERTAINTIES[uncertainty],)

    def trust(self, td, step):
        score = self.planned(td, self.required[0], step).norm(dim=-1)
        return score <= self.tau, score
