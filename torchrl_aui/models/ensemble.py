"""Probabilistic ensemble (PETS "PE") as a tensordict module.

All members' weights are stacked into ``[E, in, out]`` tensors and evaluated
with one ``baddbmm`` per layer, so a forward over every member is a handful of
batched matmuls, not a Python loop over members.
"""
from __future__ import annotations

import math
import numbers
from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

from ..processing import add_delta, delta_target, identity

__all__ = ["ProbabilisticEnsemble"]

# MKL's batched sgemm is 2-4x slower on a [in, out] row-major weight with out <= 8
# (the output layer of small-observation tasks) than on its column-major copy,
# once there are a few rows; wider layers are faster row-major (1 thread, fp32).
_NARROW_OUT = 8
_NARROW_MIN_ROWS = 16
# Many rows go through the layers in blocks whose activations ([E, block, width])
# stay in cache: 1.2-1.4x faster at [5, 1600, 500]. Blocks are a multiple of 64
# rows; their outputs matched the unblocked ones bitwise in every shape tried.
_BLOCK_BYTES = 5 * 2**19
_BLOCK_MIN_ROWS = 64


def _check_unclamped(dims: Sequence[int], obs_dim: int, margin: float | None) -> tuple[int, ...]:
    dims = tuple(dims)
    if any(isinstance(d, bool) or not isinstance(d, numbers.Integral) or not 0 <= d < obs_dim for d in dims):
        raise ValueError(f"unclamped_dims must be observation indices in [0, {obs_dim}), got {dims!r}")
    if dims and margin is None:
        raise ValueError(f"unclamped_dims {dims!r} needs state_margin: without it nothing is clamped")
    return tuple(int(d) for d in dims)


class ProbabilisticEnsemble(TensorDictModuleBase):
    """An ensemble of Gaussian MLPs predicting the next observation.

    Each member maps ``[obs_preproc(obs), action]`` (standardised with
    statistics fitted on data, see :meth:`fit_normaliser`) to the mean and
    log-variance of the training target ``targ_proc(obs, next_obs)`` (the
    state delta by default). The log-variance is kept inside learned bounds
    with softplus, as in PETS.

    As a tensordict module it reads ``in_keys = [observation, action]`` with
    shape ``[*B, O]``/``[*B, A]`` and writes, per member, the next
    observation's mean and std under ``out_keys`` with shape ``[*B, E, O]``.
    The planner uses the tensor method :meth:`predict` instead.

    Args:
        obs_dim: observation size ``O``.
        action_dim: action size ``A``.
        ensemble_size: number of members ``E``.
        hidden: hidden width.
        num_layers: number of hidden layers.
        obs_preproc, obs_postproc, targ_proc: the task's processing
            (:class:`~torchrl_aui.tasks.Task`); defaults predict deltas.
        weight_decays: one L2 coefficient per linear layer (``num_layers + 1``).
        state_margin: when set, :meth:`predict` clamps each predicted mean
            to the range of the states seen in training
            (:meth:`fit_state_bounds`) widened by this fraction of that range
            on both sides, so that a rollout cannot leave the data's range
            and a planner cannot pick actions for the rewards of states that
            do not exist. ``None`` (default): no clamp.
        unclamped_dims: observation entries the clamp leaves free, e.g. an
            angle that the model reads as its sine and cosine, whose range in
            the data is no bound on the states that exist (a torso that has
            turned 3.7 rad can turn on). Needs ``state_margin``.
        device: where parameters live.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = ProbabilisticEnsemble(4, 1, ensemble_size=3, hidden=16, num_layers=2)
        >>> td = TensorDict({"observation": torch.randn(7, 4), "action": torch.randn(7, 1)}, [7])
        >>> model(td)["ensemble", "loc"].shape
        torch.Size([7, 3, 4])
        >>> loc, var = model.predict(torch.randn(3, 10, 4), torch.randn(3, 10, 1))
        >>> loc.shape, bool((var > 0).all())
        (torch.Size([3, 10, 4]), True)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        ensemble_size: int = 5,
        hidden: int = 200,
        num_layers: int = 4,
        obs_preproc: Callable | None = None,
        obs_postproc: Callable | None = None,
        targ_proc: Callable | None = None,
        weight_decays: Sequence[float] | None = None,
        state_margin: float | None = None,
        unclamped_dims: Sequence[int] = (),
        device: torch.device | str | None = None,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_keys: Sequence[NestedKey] = (("ensemble", "loc"), ("ensemble", "scale")),
    ):
        super().__init__()
        if ensemble_size < 1 or hidden < 1 or num_layers < 1:
            raise ValueError("ensemble_size, hidden and num_layers must be >= 1")
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.ensemble_size = ensemble_size
        self.obs_preproc = obs_preproc or identity
        self.obs_postproc = obs_postproc or add_delta
        self.targ_proc = targ_proc or delta_target
        with torch.no_grad():
            feat_dim = self.obs_preproc(torch.zeros(1, obs_dim)).shape[-1]
            targ_dim = self.targ_proc(torch.zeros(1, obs_dim), torch.zeros(1, obs_dim)).shape[-1]
        self.in_dim = feat_dim + action_dim
        self.out_dim = targ_dim
        sizes = [self.in_dim] + [hidden] * num_layers + [2 * targ_dim]
        if weight_decays is None:
            weight_decays = [0.0] * (len(sizes) - 1)
        if len(weight_decays) != len(sizes) - 1:
            raise ValueError(
                f"weight_decays needs {len(sizes) - 1} values (one per linear layer), "
                f"got {len(weight_decays)}"
            )
        self.weight_decays = [float(w) for w in weight_decays]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            self.weights.append(nn.Parameter(torch.empty(ensemble_size, fan_in, fan_out, device=device)))
            self.biases.append(nn.Parameter(torch.zeros(ensemble_size, 1, fan_out, device=device)))
        self.max_logvar = nn.Parameter(torch.full((targ_dim,), 0.5, device=device))
        self.min_logvar = nn.Parameter(torch.full((targ_dim,), -10.0, device=device))
        self.register_buffer("input_loc", torch.zeros(self.in_dim, device=device))
        self.register_buffer("input_scale", torch.ones(self.in_dim, device=device))
        if state_margin is not None and not (isinstance(state_margin, numbers.Real) and 0 <= state_margin < math.inf):
            raise ValueError(f"state_margin must be None or a finite number >= 0, got {state_margin!r}")
        self.state_margin = None if state_margin is None else float(state_margin)
        self.unclamped_dims = _check_unclamped(unclamped_dims, obs_dim, self.state_margin)
        if self.state_margin is not None:
            self.register_buffer("state_low", torch.full((obs_dim,), -math.inf, device=device))
            self.register_buffer("state_high", torch.full((obs_dim,), math.inf, device=device))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Independent truncated-normal init per member (std ``1 / (2 sqrt(fan_in))``, as PETS)."""
        with torch.no_grad():
            for w, b in zip(self.weights, self.biases):
                std = 1.0 / (2.0 * math.sqrt(w.shape[1]))
                nn.init.trunc_normal_(w, std=std, a=-2 * std, b=2 * std)
                b.zero_()

    @property
    def device(self) -> torch.device:
        return self.max_logvar.device

    @property
    def flops_per_row(self) -> int:
        """Multiply-add FLOPs of one row through one member: ``2 * in * out`` summed over the linear layers.

        Biases, activations, the input standardisation and the log-variance
        bounds are not counted (they are ``O(width)`` per layer, not
        ``O(width^2)``). A planner's FLOPs are its ensemble rows times this.

        Examples:
            >>> ProbabilisticEnsemble(4, 1, ensemble_size=3, hidden=16, num_layers=2).flops_per_row
            928
        """
        return sum(2 * w.shape[1] * w.shape[2] for w in self.weights)

    # ------------------------------------------------------------------ tensors
    def features(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Un-normalised model input ``[obs_preproc(obs), action]``."""
        return torch.cat([self.obs_preproc(obs), action], dim=-1)

    @torch.no_grad()
    def fit_normaliser(self, features: torch.Tensor) -> None:
        """Fits the input standardisation on ``features`` of shape ``[N, in_dim]``."""
        if features.dim() < 1 or features.shape[-1] != self.in_dim:
            raise ValueError(
                f"fit_normaliser expects features of shape [N, {self.in_dim}], got {tuple(features.shape)}"
            )
        features = features.reshape(-1, self.in_dim).to(self.input_loc)
        if not torch.isfinite(features).all():
            raise ValueError("fit_normaliser: the data contains NaN or inf")
        self.input_loc.copy_(features.mean(0))
        scale = features.std(0, unbiased=False) if features.shape[0] > 1 else torch.ones_like(self.input_loc)
        self.input_scale.copy_(torch.where(scale < 1e-12, torch.ones_like(scale), scale))

    @torch.no_grad()
    def fit_state_bounds(self, observations: torch.Tensor) -> None:
        """Sets the clamp of :meth:`predict` from ``observations [..., O]``; does nothing without ``state_margin``.

        Examples:
            >>> import torch
            >>> model = ProbabilisticEnsemble(1, 1, ensemble_size=1, hidden=4, num_layers=1, state_margin=0.5)
            >>> model.fit_state_bounds(torch.tensor([[0.0], [2.0]]))
            >>> model.state_low.tolist(), model.state_high.tolist()
            ([-1.0], [3.0])
        """
        if self.state_margin is None:
            return
        obs = observations.reshape(-1, self.obs_dim).to(self.state_low)
        if obs.shape[0] == 0 or not torch.isfinite(obs).all():
            raise ValueError("fit_state_bounds needs at least one observation, all finite")
        low, high = obs.min(0).values, obs.max(0).values
        pad = self.state_margin * (high - low)
        self.state_low.copy_(low - pad)
        self.state_high.copy_(high + pad)
        free = list(self.unclamped_dims)
        self.state_low[free] = -math.inf
        self.state_high[free] = math.inf

    def raw(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and bounded log-variance of the target for ``features [E, N, in_dim]``."""
        if features.dim() != 3 or features.shape[0] != self.ensemble_size or features.shape[-1] != self.in_dim:
            raise ValueError(
                f"expected features of shape [{self.ensemble_size}, N, {self.in_dim}], "
                f"got {tuple(features.shape)}"
            )
        h = (features - self.input_loc) / self.input_scale
        rows = h.shape[1]
        width = max(w.shape[-1] for w in self.weights)
        block = max(_BLOCK_MIN_ROWS, _BLOCK_BYTES // (self.ensemble_size * width * h.element_size()))
        block -= block % _BLOCK_MIN_ROWS
        if rows > 2 * block:
            h = torch.cat([self._mlp(h[:, i:i + block]) for i in range(0, rows, block)], dim=1)
        else:
            h = self._mlp(h)
        mean, logvar = h.split(self.out_dim, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        return mean, logvar

    def _mlp(self, h: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.shape[-1] <= _NARROW_OUT and h.shape[1] >= _NARROW_MIN_ROWS:
                w = w.mT.contiguous().mT
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = F.silu(h)
        return h

    def predict(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Next-observation mean and variance, member ``e`` evaluating row ``e``.

        Args:
            obs: ``[E, N, O]``.
            action: ``[E, N, A]``.

        Returns:
            ``(loc, var)`` each ``[E, N, O]``; ``loc`` clamped to the fitted
            state bounds when ``state_margin`` is set.
        """
        mean, logvar = self.raw(self.features(obs, action))
        loc = self.obs_postproc(obs, mean)
        if self.state_margin is not None:
            loc = torch.maximum(torch.minimum(loc, self.state_high), self.state_low)
        return loc, logvar.exp()

    def regularizer(self) -> torch.Tensor:
        """PETS regulariser: per-layer L2 decay plus ``0.01 (sum max_logvar - sum min_logvar)``."""
        reg = 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        for decay, w in zip(self.weight_decays, self.weights):
            if decay:
                reg = reg + decay * 0.5 * w.square().sum()
        return reg

    # -------------------------------------------------------------- tensordict
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        action = tensordict.get(self.in_keys[1])
        if (obs.shape[-1] != self.obs_dim or action.shape[-1] != self.action_dim
                or obs.shape[:-1] != action.shape[:-1]):
            raise ValueError(
                f"expected observation [..., {self.obs_dim}] and action [..., {self.action_dim}] "
                f"with the same batch dims, "
                f"got {tuple(obs.shape)} and {tuple(action.shape)}"
            )
        batch = obs.shape[:-1]
        E = self.ensemble_size
        o = obs.reshape(1, -1, self.obs_dim).expand(E, -1, -1)
        a = action.reshape(1, -1, self.action_dim).expand(E, -1, -1)
        loc, var = self.predict(o, a)
        loc = loc.transpose(0, 1).reshape(*batch, E, self.obs_dim)
        scale = var.sqrt().transpose(0, 1).reshape(*batch, E, self.obs_dim)
        tensordict.set(self.out_keys[0], loc)
        tensordict.set(self.out_keys[1], scale)
        return tensordict
