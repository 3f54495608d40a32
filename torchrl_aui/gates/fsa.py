"""First Step Alike (FSA): is the last error like the errors right after replanning?"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .gate import ReplanGate, check_nonnegative, check_optional_count, level_label

__all__ = ["FSA"]

RULES = ("percentile", "gaussian")


class FSA(ReplanGate):
    """Trusts the plan while the last prediction error fits the step-0 error distribution.

    The error of the step just executed is the Euclidean distance
    ``eps = ||s - plan.obs.loc[step - 1]||`` between the state reached and its
    imagined mean. It is compared with ``E``, a sample of errors made right
    after replanning (plan step 0), as in the paper's Alg. 3:

    * ``rule="percentile"``: trust iff ``eps <= P_c(E)``, the ``c``-quantile
      of ``E`` (``c`` in ``(0, 1]``, linear interpolation as
      :func:`torch.quantile` / ``numpy.percentile``);
    * ``rule="gaussian"``: trust iff ``eps <= mu_0 + c * theta_0`` (mean and
      population std of ``E``, ``c >= 0``), the one-sided rule.

    ``E`` must be given before use with :meth:`calibrate` (raw errors),
    :meth:`calibrate_from_model` (transitions and the ensemble) or
    :meth:`calibrate_from_rollout` (data collected by a
    :class:`~torchrl_aui.gated.GatedPlanner`). It lives in the ``errors``
    buffer, so it is saved and loaded with ``state_dict``. With ``window=M``
    only the last ``M`` errors are kept and every step-0 error met online is
    appended after the decision it takes part in; ``E`` then follows the
    model as it trains. The window is shared by all rows and episodes (it is
    model state, not episode state).

    The score is ``eps`` itself (state units); :meth:`threshold_from_score`
    converts an error into the ``c`` that puts it on the boundary.

    Args:
        c: the percentile level or the number of std.
        rule: ``"percentile"`` (the paper's choice, as errors were not
            Gaussian) or ``"gaussian"``.
        window: keep only the last ``window`` errors and append online ones.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gate = FSA(0.5).calibrate(torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5]))
        >>> round(gate.error_threshold, 6)
        0.3
        >>> td = TensorDict({
        ...     "observation": torch.tensor([[0.3, 0.0], [0.0, 0.4]]),
        ...     ("plan", "action"): torch.zeros(2, 3, 1),
        ...     ("plan", "obs", "loc"): torch.zeros(2, 3, 2),
        ...     ("plan", "step"): torch.zeros(2, 1, dtype=torch.long),
        ... }, [2])
        >>> gate(td)["gate", "replan"].squeeze(-1).tolist()
        [False, True]
    """

    required = ("observation", "obs_loc")
    threshold_name = "c"
    initial_threshold = 0.5

    @classmethod
    def label(cls, name, params):
        return level_label(name, params)

    def __init__(self, c: float, rule: str = "percentile", *, window: int | None = None):
        super().__init__()
        if rule not in RULES:
            raise ValueError(f"FSA: rule must be one of {RULES}, got {rule!r}")
        c = check_nonnegative("c", c, "FSA")
        if rule == "percentile" and not 0.0 < c <= 1.0:
            raise ValueError(f"FSA: with rule='percentile', c is a quantile level in (0, 1], got {c}")
        self.c = c
        self.rule = rule
        self.window = check_optional_count("window", window, "FSA")
        self.register_buffer("errors", torch.zeros(0))
        self._thr = None

    # ---------------------------------------------------------- calibration
    @torch.no_grad()
    def calibrate(self, errors: torch.Tensor) -> "FSA":
        """Sets ``E`` to ``errors`` (any shape, flattened; the last ``window`` with a window)."""
        errors = torch.as_tensor(errors, dtype=torch.get_default_dtype()).detach().reshape(-1)
        if errors.numel() == 0:
            raise ValueError("FSA.calibrate: got no errors")
        if not torch.isfinite(errors).all() or (errors < 0).any():
            raise ValueError("FSA.calibrate: errors must be finite and >= 0")
        if self.window is not None:
            errors = errors[-self.window:]
        self.errors = errors.clone().to(self.errors.device)
        self._thr = None
        return self

    @torch.no_grad()
    def calibrate_from_model(self, model, obs: torch.Tensor, action: torch.Tensor,
                             next_obs: torch.Tensor) -> "FSA":
        """Step-0 errors of transitions ``(obs, action, next_obs)`` (each ``[N, .]``) under ``model``.

        The planner's step-0 imagined mean is the average of the members'
        predicted means from the true state, so this is the error a replan
        at ``obs`` executing ``action`` would have made.
        """
        return self.calibrate(step0_model_errors(model, obs, action, next_obs))

    def on_model_update(self, model, data: TensorDictBase) -> None:
        """Recomputes ``E`` as the step-0 errors of the transitions ``data`` under the refitted ``model``."""
        self.calibrate_from_model(model, data["observation"], data["action"], data["next", "observation"])

    def calibrate_from_rollout(self, td: TensorDictBase) -> "FSA":
        """Calibrates from a rollout of a gated planner; see :meth:`step0_errors`."""
        return self.calibrate(self.step0_errors(td))

    def step0_errors(self, td: TensorDictBase) -> torch.Tensor:
        """``||next observation - plan.obs.loc[0]||`` on the steps of ``td`` that replanned (plan step 0).

        ``td`` is collected data (any batch shape) holding the plan step and
        imagined means written by the planner and ``("next", observation)``.
        """
        obs_key = self.keys["observation"]
        next_key = ("next", *obs_key) if isinstance(obs_key, tuple) else ("next", obs_key)
        for key in (next_key, self.keys["obs_loc"], self.keys["plan_step"]):
            if td.get(key, None) is None:
                raise KeyError(f"FSA.step0_errors needs {key!r} in the rollout")
        replanned = td.get(self.keys["plan_step"]).squeeze(-1) == 0
        pred = td.get(self.keys["obs_loc"])[..., 0, :]
        err = (td.get(next_key) - pred).norm(dim=-1)
        return err[replanned]

    @property
    def calibrated(self) -> bool:
        """Whether ``E`` holds at least one error."""
        return self.errors.numel() > 0

    def _require_calibration(self) -> None:
        if not self.calibrated:
            raise RuntimeError(
                "FSA has no error distribution E yet: call calibrate(errors), "
                "calibrate_from_model(...) or calibrate_from_rollout(td) first "
                "(or load_state_dict of a calibrated FSA)"
            )

    @property
    def error_threshold(self) -> float:
        """The largest trusted error: ``P_c(E)`` or ``mu_0 + c theta_0``."""
        self._require_calibration()
        if self._thr is None:
            e = self.errors
            if self.rule == "percentile":
                self._thr = float(torch.quantile(e, self.c))
            else:
                self._thr = float(e.mean() + self.c * e.std(unbiased=False))
        return self._thr

    def threshold_from_score(self, score: float) -> float:
        """The ``c`` whose error threshold equals the error ``score``."""
        self._require_calibration()
        e = self.errors
        if self.rule == "gaussian":
            std = float(e.std(unbiased=False))
            gap = score - float(e.mean())
            if std == 0.0:
                return 0.0 if gap <= 0 else float("inf")
            return max(gap / std, 0.0)
        s, _ = e.sort()
        m = s.numel()
        if m == 1:
            return 1.0
        j = int(torch.searchsorted(s, torch.tensor([score], dtype=s.dtype)).item())
        if j == 0:
            return 1e-9
        if j >= m:
            return 1.0
        lo, hi = float(s[j - 1]), float(s[j])
        pos = (j - 1) + (score - lo) / (hi - lo)
        return min(max(pos / (m - 1), 1e-9), 1.0)

    # --------------------------------------------------------------- gating
    def trust(self, td, step):
        obs = td.get(self.keys["observation"])
        err = (obs - self.executed(td, "obs_loc", step).to(obs)).norm(dim=-1)
        ok = err <= self.error_threshold
        if self.window is not None:
            first = err[step == 1]
            if first.numel():
                self.errors = torch.cat([self.errors, first.to(self.errors)])[-self.window:]
                self._thr = None
        return ok, err

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "errors"
        if key in state_dict:
            self.errors = torch.empty_like(state_dict[key], device=self.errors.device)
            self._thr = None
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        return f"c={self.c}, rule={self.rule!r}, window={self.window}, errors={self.errors.numel()}"


@torch.no_grad()
def step0_model_errors(model, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """``||next_obs - mean_e loc_e(obs, action)||`` for ``[N, .]`` transitions under an ensemble."""
    E = model.ensemble_size
    o = obs.reshape(1, -1, obs.shape[-1]).expand(E, -1, -1)
    a = action.reshape(1, -1, action.shape[-1]).expand(E, -1, -1)
    loc, _ = model.predict(o, a)
    return (next_obs.reshape(-1, next_obs.shape[-1]) - loc.mean(0)).norm(dim=-1)
