"""ReturnGap: does the rest of the plan, re-projected from the real state, still earn what it should?"""
from __future__ import annotations

import torch

from .gate import gather_steps
from .projection import ProjectionGate, _choice

__all__ = ["ReturnGap", "REFERENCES"]

REFERENCES = ("plan", "planned_state")


class ReturnGap(ProjectionGate):
    """Replans when the re-projected reward of the remaining plan falls short of a reference.

    Not one of the paper's gates: it is designed from what FUT and BICHO were
    measured to do on PETS Cartpole (docs/results.md). Both compare
    distributions by a KL, whose scale comes from the plan's variances: FUT's
    grows with plan age by construction, and BICHO's explodes where the
    predicted reward is nearly certain and vanishes where the reward is flat.
    ReturnGap asks the question replanning answers, in reward units: after
    each executed step the remaining actions are re-projected from the real
    state (as for FUT and BICHO), and the score is the reference's mean reward
    minus the re-projection's, reduced over the window. The plan is kept
    while the shortfall is ``< beta``; a real state that does better than the
    reference (a negative score) keeps it.

    ``reference`` chooses what the re-projection is held against:

    * ``"plan"``: the rewards the plan imagined when it was made (at the steps
      ``align`` picks). They come from the particle mixture ``i`` steps deep,
      which is wider than the re-projection and, where the reward is concave,
      lower: the shortfall is then biased towards keeping old plans.
    * ``"planned_state"``: the same remaining actions re-projected from the
      state the plan expected to be in now (its mean, ``plan.obs.loc[i - 1]``),
      with the same particle count and the same noise (common random
      numbers): the shortfall is the reward the deviation of the real state
      from the plan costs, by the model's own account. Twice the gate's model
      rows; ``align`` is ignored.

    With ``two_sided=True`` the score is the absolute difference instead, so
    a future that looks better than the reference also replans. With
    ``align="plan_start"`` and ``reference="plan"`` that makes an equilibrium
    test in reward units (BICHO's motivation without its KL): the plan is kept
    while the rewards it now promises for the next steps are those it
    promised for its first steps.

    ``beta`` is in the task's reward units per window (``reduce="sum"``) or
    per step (``"mean"``). The window and reduction options are
    :class:`~torchrl_aui.gates.ProjectionGate`'s; ``lookahead=H`` compares the
    whole rest of the plan.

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
        >>> td["plan", "step"] += 1  # one step of the plan was executed
        >>> gate = ReturnGap(beta=1e3, lookahead=6, planner=planner, reference="planned_state")
        >>> gate(td)["gate", "replan"].squeeze(-1).tolist()
        [False, False]
    """

    def __init__(self, beta: float, lookahead: int, *, reference: str = "plan", two_sided: bool = False,
                 **options):
        super().__init__(beta, lookahead, **options)
        self.reference = _choice(type(self).__name__, "reference", reference, REFERENCES)
        if not isinstance(two_sided, bool):
            raise ValueError(f"{type(self).__name__}: two_sided must be True or False, got {two_sided!r}")
        self.two_sided = two_sided
        self.required = ("observation", "plan_action", "reward_loc" if reference == "plan" else "obs_loc")

    def step_scores(self, td, obs, window):
        if self.reference == "plan":
            reached = self.project(obs, window.actions).reward_loc[:, 0]
            expected = gather_steps(td.get(self.keys["reward_loc"]), window.ref)[..., 0].to(reached)
        else:
            planned = self.executed(td, "obs_loc", window.step).to(obs)
            both = self.project(torch.cat([obs, planned]), window.actions.repeat(2, 1, 1), noise_groups=2)
            reached, expected = both.reward_loc[:, 0].chunk(2)
        gap = expected - reached
        return gap.abs() if self.two_sided else gap

    def extra_repr(self) -> str:
        return super().extra_repr() + f", reference={self.reference!r}, two_sided={self.two_sided}"
