"""Warm-started CEM over a fused TS-inf rollout (the PETS planner)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .. import keys as K
from .ensemble_planner import EnsemblePlannerBase, check_finite_observation, check_sizes
from .model_env import EnsembleModelEnv

__all__ = ["CEMPlanner", "check_finite_observation"]


class CEMPlanner(EnsemblePlannerBase):
    """PETS' cross-entropy-method MPC planner over a probabilistic ensemble.

    Each call optimises an ``H``-step action sequence for every batch row:
    ``iterations`` rounds of sampling ``population`` candidates from a
    truncated normal (two std, variance capped by the squared half-distance to
    the action bounds), scoring them by the particle-mean return of a fused
    TS-inf rollout, and moving mean and variance towards the ``elites`` with
    momentum ``alpha`` (``new = alpha * old + (1 - alpha) * elites``). The
    first call after a reset starts from the bounds' midpoint; later calls
    start from the previous plan shifted by the steps executed since it was
    made (``plan.step + 1``), padded with the midpoint.

    Besides ``"action"`` (the plan's first step), it writes the whole plan and
    one more rollout of it with ``particles`` particles: the imagined state
    and reward distributions that the replanning gates read (keys in
    :mod:`torchrl_aui.keys`). Rows in a batch are planned independently.

    ``in_keys`` are the observation and the warm-start entries: ``is_init``,
    the stored plan and its step. Only the observation is required; the
    others are read when present (the primer of
    :meth:`make_tensordict_primer` provides them), so a wrapper that selects
    the inputs by ``in_keys`` keeps the warm start.

    Non-finite values: a particle whose imagined return is NaN or inf (a
    diverging or NaN-poisoned ensemble member, a reward that is not finite)
    is left out of its candidate's mean return (see
    :func:`~torchrl_aui.planners.imagine`), so one bad member of five leaves
    planning to the other four; a candidate none of whose particles is
    finite ranks last. The first time this happens the planner warns once
    (``RuntimeWarning``), and :attr:`counters` counts both. A non-finite
    observation cannot be planned from: it raises a ``ValueError`` naming the
    key and the row.

    Args:
        env: an :class:`~torchrl_aui.planners.EnsembleModelEnv` (its ensemble,
            reward, particles and action bounds are used).
        planning_horizon: ``H``.
        population, elites, iterations, alpha: CEM sizes.
        warm_start: shift the previous plan instead of cold-starting.
        device: moves ``env`` (in place: its specs and ensemble) there.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv
        >>> model = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden=8, num_layers=1)
        >>> reward = lambda o, a, n: -n.square().sum(-1)
        >>> env = EnsembleModelEnv(model, reward, -torch.ones(2), torch.ones(2), particles=2)
        >>> planner = CEMPlanner(env, planning_horizon=5, population=16, elites=4, iterations=2)
        >>> td = planner(TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> td["action"].shape, td["plan", "action"].shape, td["plan", "obs", "loc"].shape
        (torch.Size([4, 2]), torch.Size([4, 5, 2]), torch.Size([4, 5, 3]))
    """

    def __init__(
        self,
        env: EnsembleModelEnv,
        planning_horizon: int,
        population: int = 100,
        elites: int = 10,
        iterations: int = 3,
        alpha: float = 0.1,
        *,
        warm_start: bool = True,
        action_key: NestedKey = K.ACTION,
        device=None,
    ):
        check_sizes(type(self).__name__, planning_horizon, population, elites, iterations, alpha)
        super().__init__(env, planning_horizon, warm_start=warm_start, action_key=action_key, device=device)
        self.population = population
        self.elites = elites
        self.iterations = iterations
        self.alpha = alpha

    def _search(self, td: TensorDictBase, obs: torch.Tensor, mean: torch.Tensor) -> tuple[torch.Tensor, dict]:
        return self.optimise(obs, mean), {}

    def optimise(self, obs: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Runs CEM from ``mean [N, H, A]`` for start states ``obs [N, O]``; returns the final mean."""
        low, high = self.action_low, self.action_high
        var = self._initial_var(mean)
        n, H, A = mean.shape
        noise = mean.new_empty(n, self.population, H, A)
        for _ in range(self.iterations):
            cap = torch.minimum((mean - low) / 2, (high - mean) / 2).square()
            std = torch.minimum(cap, var).sqrt()
            torch.nn.init.trunc_normal_(noise, 0.0, 1.0, -2.0, 2.0)
            samples = mean.unsqueeze(1) + std.unsqueeze(1) * noise
            result = self._evaluate(obs, samples)
            idx = result.returns.topk(self.elites, dim=1).indices
            elite = samples.gather(1, idx.view(n, -1, 1, 1).expand(n, self.elites, H, A))
            mean = self.alpha * mean + (1 - self.alpha) * elite.mean(1)
            var = self.alpha * var + (1 - self.alpha) * elite.var(1, unbiased=False)
        return mean
