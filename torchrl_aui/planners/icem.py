"""Improved CEM (iCEM, Pinneri et al. 2020) over the fused TS-inf rollout."""
from __future__ import annotations

import math
import numbers

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from .. import keys as K
from .ensemble_planner import EnsemblePlannerBase, check_sizes
from .model_env import EnsembleModelEnv

__all__ = ["ICEMPlanner", "colored_noise", "PLAN_ELITES"]

PLAN_ELITES: NestedKey = K.PLAN_ELITES
"""Default key of the elites :class:`ICEMPlanner` keeps for its next plan, ``[*B, k, H, A]``."""


def colored_noise(shape: tuple[int, ...], horizon: int, beta: float, *, dtype=None, device=None) -> torch.Tensor:
    """Gaussian noise ``[*shape, horizon]`` with power spectrum ``~ 1/f^beta`` along the last dim, unit variance.

    Each of the ``prod(shape)`` sequences is drawn independently in the
    frequency domain (standard complex Gaussian coefficients scaled by
    ``f^(-beta/2)``, the zero frequency given the lowest non-zero frequency's
    scale) and brought back with one batched ``irfft``; the result is divided
    by its exact standard deviation, so every entry has mean 0 and variance
    1 whatever ``beta``. ``beta = 0`` is white noise; larger ``beta`` gives
    smoother, more correlated sequences (the iCEM paper uses 2-4).

    Args:
        shape: the batch shape.
        horizon: sequence length ``H`` (the time axis).
        beta: the exponent, ``>= 0``.
        dtype, device: of the result (default float32 on the CPU).

    Examples:
        >>> x = colored_noise((20000,), 16, 2.0)
        >>> x.shape, round(float(x.var()), 1)
        (torch.Size([20000, 16]), 1.0)
        >>> lag1 = lambda x: float((x[:, 1:] * x[:, :-1]).mean())
        >>> lag1(colored_noise((20000,), 16, 0.0)) < 0.05 < 0.5 < lag1(x)
        True
    """
    if not isinstance(beta, numbers.Real) or isinstance(beta, bool) or not beta >= 0 or math.isinf(beta):
        raise ValueError(f"colored_noise: beta must be a finite number >= 0, got {beta!r}")
    if horizon < 1:
        raise ValueError(f"colored_noise: horizon must be >= 1, got {horizon}")
    freqs = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    if horizon > 1:
        freqs[0] = freqs[1]
        scale = freqs.pow(-beta / 2)
    else:
        scale = torch.ones(1, dtype=torch.float64)
    weight = torch.full_like(scale, 4.0)  # a (k, H - k) pair of an irfft adds 4 s_k^2 / H^2 to the variance
    weight[0] = 1.0
    imag = torch.ones_like(scale)
    imag[0] = 0.0
    if horizon % 2 == 0 and horizon > 1:
        weight[-1], imag[-1] = 1.0, 0.0  # the Nyquist term is real
    std = (weight * scale.square()).sum().sqrt() / horizon
    scale, imag = (scale / std).to(dtype or torch.float32), imag.to(dtype or torch.float32)
    real_part = torch.randn(*shape, len(freqs), dtype=dtype, device=device) * scale.to(device)
    imag_part = torch.randn(*shape, len(freqs), dtype=dtype, device=device) * (scale * imag).to(device)
    return torch.fft.irfft(torch.complex(real_part, imag_part), n=horizon)


def _check_icem(decay, keep_elites, noise_beta, execute_best) -> None:
    for name, value in (("decay", decay), ("keep_elites", keep_elites), ("noise_beta", noise_beta)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"ICEMPlanner: {name} must be a finite number, got {value!r}")
    if decay < 1:
        raise ValueError(f"ICEMPlanner: decay must be >= 1 (the population shrinks by it), got {decay!r}")
    if not 0 <= keep_elites <= 1:
        raise ValueError(f"ICEMPlanner: keep_elites must be a fraction in [0, 1], got {keep_elites!r}")
    if noise_beta < 0:
        raise ValueError(f"ICEMPlanner: noise_beta must be >= 0 (0 is white noise), got {noise_beta!r}")
    if not isinstance(execute_best, bool):
        raise ValueError(f"ICEMPlanner: execute_best must be True or False, got {execute_best!r}")


class ICEMPlanner(EnsemblePlannerBase):
    """Improved cross-entropy method (iCEM, Pinneri et al. 2020) over a probabilistic ensemble.

    Like :class:`~torchrl_aui.planners.CEMPlanner` it optimises an ``H``-step
    action sequence per batch row by scoring candidates with the
    particle-mean return of the fused TS-inf rollout, warm-starts from the
    previous plan shifted by the steps executed, and writes the same plan
    and imagined-distribution keys, so every gate and
    :class:`~torchrl_aui.gated.GatedPlanner` work with it unchanged. What
    iCEM changes:

    * candidates are ``mean + std * colored_noise`` (:func:`colored_noise`,
      exponent ``noise_beta`` along time, per action dimension), clipped to
      the action bounds;
    * iteration ``i`` samples ``N_i = max(population * decay^-i, 2 * elites)``
      candidates (never more than ``population``);
    * ``round(keep_elites * elites)`` of the best elites of one iteration are
      evaluated again in the next; at the first iteration of a plan they are
      the previous plan's kept elites, shifted like the mean (their steps
      past the stored plan filled with fresh samples); they are stored under
      ``("plan", "elites")`` (key name ``plan_elites``), carried by the
      primer;
    * the last iteration also evaluates the mean itself;
    * ``execute_best``: the plan is the best candidate evaluated in any
      iteration instead of the final mean.

    Mean and variance move towards the elites with momentum ``alpha`` as in
    CEM. :attr:`counters` are CEM's; ``model_rows`` and ``flops`` count every
    candidate evaluated (fresh, kept and the mean) and the final rollout.

    Under a :class:`~torchrl_aui.gated.GatedPlanner` the stored elites are
    one of :attr:`state_keys`, which the wrapper passes with a replan of only
    some rows of a batch, so those rows keep them as a whole-batch replan does.

    Args:
        env: an :class:`~torchrl_aui.planners.EnsembleModelEnv`.
        planning_horizon: ``H``.
        population: ``N``, the first iteration's fresh candidates.
        elites: elites per iteration.
        iterations: iterations per plan.
        alpha: momentum of the mean and variance.
        decay: ``gamma >= 1``, the population's decay per iteration (paper: 1.25).
        keep_elites: fraction of the elites kept for the next iteration and
            plan, in ``[0, 1]`` (paper: 0.3).
        noise_beta: the colored-noise exponent, ``>= 0`` (paper: 2-4).
        execute_best: plan the best candidate instead of the mean.
        warm_start: shift the previous plan (and elites) instead of cold-starting.
        device: moves ``env`` (in place) there.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import EnsembleModelEnv, ICEMPlanner
        >>> model = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden=8, num_layers=1)
        >>> reward = lambda o, a, n: -n.square().sum(-1)
        >>> env = EnsembleModelEnv(model, reward, -torch.ones(2), torch.ones(2), particles=2)
        >>> planner = ICEMPlanner(env, planning_horizon=5, population=16, elites=4, iterations=3)
        >>> planner.populations
        [16, 12, 10]
        >>> td = planner(TensorDict({"observation": torch.randn(4, 3)}, [4]))
        >>> td["action"].shape, td["plan", "action"].shape, td["plan", "elites"].shape
        (torch.Size([4, 2]), torch.Size([4, 5, 2]), torch.Size([4, 1, 5, 2]))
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
        decay: float = 1.25,
        keep_elites: float = 0.3,
        noise_beta: float = 2.0,
        execute_best: bool = False,
        warm_start: bool = True,
        action_key: NestedKey = K.ACTION,
        device=None,
    ):
        check_sizes(type(self).__name__, planning_horizon, population, elites, iterations, alpha)
        _check_icem(decay, keep_elites, noise_beta, execute_best)
        super().__init__(env, planning_horizon, warm_start=warm_start, action_key=action_key, device=device,
                         extra_keys=("plan_elites",))
        self.population, self.elites, self.iterations, self.alpha = population, elites, iterations, alpha
        self.decay, self.keep_elites, self.noise_beta = float(decay), float(keep_elites), float(noise_beta)
        self.execute_best = execute_best

    @property
    def populations(self) -> list[int]:
        """Fresh candidates per iteration: ``max(int(N * decay^-i), min(N, 2 * elites))``."""
        floor = min(self.population, 2 * self.elites)
        return [max(int(self.population * self.decay ** -i), floor) for i in range(self.iterations)]

    @property
    def kept(self) -> int:
        """Elites carried to the next iteration and plan, ``round(keep_elites * elites)``."""
        return int(round(self.keep_elites * self.elites))

    @property
    def candidates_per_plan(self) -> int:
        """Candidates evaluated per row and plan when the previous plan's elites are available."""
        return sum(self.populations) + self.iterations * self.kept + 1

    def _primer_shapes(self) -> dict:
        shapes = super()._primer_shapes()
        shapes["plan_elites"] = (self.kept, self.horizon, self.model.action_dim)
        return shapes

    def _stored_elites(self, td: TensorDictBase, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The previous plan's kept elites shifted ``[n, k, H, A]`` and where they are valid ``[n, 1, H, 1]``."""
        prev = td.get(self._keys["plan_elites"], None) if self.warm_start else None
        k, H, A = self.kept, self.horizon, self.model.action_dim
        if prev is None or not k or prev.shape[-3:] != (k, H, A) or prev.numel() != n * k * H * A:
            return None
        shifted, valid = self._shift(td, prev.reshape(n, k, H, A).to(self.action_low))
        return shifted, valid.view(n, 1, H, 1)

    def _sample(self, mean: torch.Tensor, std: torch.Tensor, size: int) -> torch.Tensor:
        """``size`` clipped colored-noise candidates around ``mean [n, H, A]``: ``[n, size, H, A]``."""
        n, H, A = mean.shape
        noise = colored_noise((n, size, A), H, self.noise_beta, dtype=mean.dtype, device=mean.device)
        samples = mean.unsqueeze(1) + std.unsqueeze(1) * noise.transpose(-1, -2)
        return torch.maximum(torch.minimum(samples, self.action_high), self.action_low)

    def _search(self, td: TensorDictBase, obs: torch.Tensor, mean: torch.Tensor) -> tuple[torch.Tensor, dict]:
        plan, kept = self.optimise(obs, mean, self._stored_elites(td, mean.shape[0]))
        return plan, {"plan_elites": kept}

    def optimise(self, obs: torch.Tensor, mean: torch.Tensor,
                 stored: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Runs iCEM from ``mean [N, H, A]`` for start states ``obs [N, O]``.

        ``stored`` is the previous plan's shifted elites and their valid
        steps (``_stored_elites``), or ``None``. Returns the plan (the
        final mean, or the best candidate with ``execute_best``) and the
        kept elites ``[N, k, H, A]``.
        """
        n, H, A = mean.shape
        k = self.kept
        var = self._initial_var(mean)
        best, best_return = mean.clone(), mean.new_full((n,), -math.inf)
        kept = None
        if stored is not None:
            fill = self._sample(mean, var.sqrt(), k)
            kept = torch.where(stored[1], stored[0], fill)
        for i, size in enumerate(self.populations):
            parts = [self._sample(mean, var.sqrt(), size)]
            parts += [kept] if kept is not None and k else []
            parts += [mean.unsqueeze(1)] if i == self.iterations - 1 else []
            samples = torch.cat(parts, 1) if len(parts) > 1 else parts[0]
            returns = self._evaluate(obs, samples).returns
            top = returns.topk(min(self.elites, samples.shape[1]), dim=1)
            elite = samples.gather(1, top.indices.view(n, -1, 1, 1).expand(-1, -1, H, A))
            mean = self.alpha * mean + (1 - self.alpha) * elite.mean(1)
            var = self.alpha * var + (1 - self.alpha) * elite.var(1, unbiased=False)
            kept = elite[:, :k]
            better = top.values[:, 0] > best_return
            best = torch.where(better.view(n, 1, 1), elite[:, 0], best)
            best_return = torch.where(better, top.values[:, 0], best_return)
        return (best if self.execute_best else mean), kept
