"""A TorchRL model-based env over the ensemble, with TS-inf particles in the observation."""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from ..models.ensemble import ProbabilisticEnsemble
from .imagine import check_particles

__all__ = ["EnsembleModelEnv"]


class EnsembleModelEnv(ModelBasedEnvBase):
    """Imagined environment: the observation holds ``P`` particles ``[*B, P, O]``.

    With a ``termination_fn`` an imagined state is done once all its particles
    have terminated (the fused planner masks particles one by one instead).

    Particle ``p`` is always stepped by member ``p % E`` (TS-inf); the reward
    is the particles' mean ``[*B, 1]``. This is what TorchRL's own planners
    (``torchrl.modules.CEMPlanner``) roll out; :class:`~torchrl_aui.planners.CEMPlanner`
    takes it for its specs and components but runs its own fused loop.

    Args:
        model: the ensemble.
        reward_fn: batched ``r(obs, action, next_obs) -> [...]``.
        action_low, action_high: ``[A]`` bounds.
        particles: particles per imagined state (multiple of ``E``).
        termination_fn: optional batched ``done(obs, action, next_obs)``.
    """

    def __init__(
        self,
        model: ProbabilisticEnsemble,
        reward_fn: Callable,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        *,
        particles: int = 20,
        termination_fn: Callable | None = None,
        device=None,
    ):
        device = device if device is not None else model.device
        super().__init__(model, device=device, batch_size=torch.Size([]))
        check_particles(particles, model.ensemble_size)
        self.particles = particles
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        O, A = model.obs_dim, model.action_dim
        self.observation_spec = Composite(observation=Unbounded((particles, O), device=device))
        self.action_spec = Bounded(
            low=torch.as_tensor(action_low, dtype=torch.float32).to(device),
            high=torch.as_tensor(action_high, dtype=torch.float32).to(device),
            shape=(A,),
            device=device,
        )
        self.reward_spec = Unbounded((1,), device=device)
        member = torch.arange(particles, device=device) % model.ensemble_size
        self.register_buffer("_order", torch.argsort(member, stable=True))
        self.register_buffer("_inverse", torch.argsort(self._order))

    @property
    def model(self) -> ProbabilisticEnsemble:
        return self.world_model

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")  # [*B, P, O]
        action = tensordict.get("action")  # [*B, A]
        batch = obs.shape[:-2]
        E, P, O = self.model.ensemble_size, self.particles, obs.shape[-1]
        m = P // E
        a = action.unsqueeze(-2).expand(*batch, P, action.shape[-1])
        # group particles by member: [E, prod(B) * m, .]
        o = obs[..., self._order, :].reshape(-1, E, m, O).transpose(0, 1).reshape(E, -1, O)
        a_ = a[..., self._order, :].reshape(-1, E, m, a.shape[-1]).transpose(0, 1).reshape(E, -1, a.shape[-1])
        loc, var = self.model.predict(o, a_)
        nxt = loc + var.sqrt() * torch.randn_like(loc)
        r = self.reward_fn(o, a_, nxt)
        if self.termination_fn is not None:
            d = self.termination_fn(o, a_, nxt).reshape(E, -1, m).transpose(0, 1).reshape(*batch, P)
            done = d.all(-1, keepdim=True)
        else:
            done = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        nxt = nxt.reshape(E, -1, m, O).transpose(0, 1).reshape(*batch, P, O)[..., self._inverse, :]
        r = r.reshape(E, -1, m).transpose(0, 1).reshape(*batch, P)
        out = TensorDict(
            {"observation": nxt, "reward": r.mean(-1, keepdim=True), "done": done, "terminated": done.clone()},
            batch_size=tensordict.batch_size,
            device=self.device,
        )
        return out

    def _reset(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        if tensordict is not None and "observation" in tensordict.keys():
            obs = tensordict.get("observation")
            if obs.shape[-2:] != (self.particles, self.model.obs_dim):
                obs = obs.unsqueeze(-2).expand(*obs.shape[:-1], self.particles, obs.shape[-1])
            batch = obs.shape[:-2]
        else:
            batch = tensordict.batch_size if tensordict is not None else torch.Size([])
            obs = torch.zeros(*batch, self.particles, self.model.obs_dim, device=self.device)
        done = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {"observation": obs.clone(), "done": done, "terminated": done.clone()},
            batch_size=batch,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            torch.manual_seed(seed)
