"""The replanning-gate interface shared by every gate.

A gate answers, for every batch row and at every time step, "can the agent
keep executing its current plan, or must it replan?". :class:`ReplanGate`
applies the rules every gate shares and hands the remaining rows to one small
method, :meth:`ReplanGate.trust`, that a concrete gate implements.

Step semantics (the contract with :class:`~torchrl_aui.planners.CEMPlanner`):
the stored ``("plan", "step")`` is the plan index of the action executed at
the *previous* time step, so at this step the *candidate* index is
``step = stored + 1``. The transition just observed was caused by
``plan.action[step - 1]`` and was imagined as ``plan.obs[step - 1]``; the
actions still to come are ``plan.action[step:]``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import TensorSpec

from .. import keys as K

__all__ = ["GateDecision", "ReplanGate", "GATE_KEY_NAMES"]

GATE_KEY_NAMES: tuple[str, ...] = (
    "observation", "is_init", "plan_action", "plan_step", "obs_loc", "obs_scale", "obs_epistemic", "obs_model_scale",
    "reward_loc", "reward_scale", "replan", "score", "episode_steps", "episode_replans", "episode_fresh_log",
    "episode_fresh",
)
"""The names of :data:`torchrl_aui.keys.DEFAULT_KEYS` a gate may read or write, for :meth:`ReplanGate.set_keys`."""

_PER_STEP = ("plan_action", "obs_loc", "obs_scale", "obs_epistemic", "obs_model_scale", "reward_loc", "reward_scale")


@dataclass
class GateDecision:
    """What :meth:`ReplanGate.decide` found for a batch ``[*B]``.

    Attributes:
        replan: ``[*B, 1]`` bool, the row must call the planner now.
        score: ``[*B, 1]`` float, the gate's statistic; NaN where the gate
            was not consulted (a forced replan).
        step: ``[*B, 1]`` int64, the candidate plan index ``stored + 1``,
            i.e. the number of actions of the current plan executed so far;
            0 on rows that have no plan or were just reset.
        forced: ``[*B, 1]`` bool, the replan came from a shared rule (reset,
            no plan, plan used up) rather than from the gate.
        state: the gate's next per-row state (see :meth:`ReplanGate.primer_specs`).
    """

    replan: torch.Tensor
    score: torch.Tensor
    step: torch.Tensor
    forced: torch.Tensor
    state: dict = field(default_factory=dict)


class ReplanGate(TensorDictModuleBase):
    """Base class of the replanning gates (template method).

    Calling a gate on a tensordict writes ``("gate", "replan")`` and
    ``("gate", "score")``. The base class decides on its own, without asking
    the subclass, that a row must replan when

    * ``is_init`` is true (the env was just reset),
    * there is no plan yet (no ``("plan", "action")`` / ``("plan", "step")``
      entry, or a negative step),
    * the plan is used up (candidate index ``>= H``), or older than
      :meth:`plan_limit` allows (a combinator's cap, e.g.
      :meth:`with_max_age`).

    The other rows are gathered into one flat sub-batch and passed to
    :meth:`trust`, the one method a gate implements. Its score is written for
    those rows and NaN elsewhere.

    A gate that needs memory between steps declares it in
    :meth:`primer_specs`; :meth:`trust` reads it from and writes it to the
    sub-batch it receives. The state is per plan: it is zeroed on every row
    that replans. :class:`~torchrl_aui.gated.GatedPlanner` puts these specs in
    its primer so the state survives collectors and batched envs.

    Class attributes a subclass sets:

    * ``required``: key names (see :attr:`keys`) that :meth:`trust` reads;
      the base class checks they are present and shaped ``[*B, H, D]`` (plan
      entries) or ``[*B, D]`` (``observation``) before calling it.
    * ``threshold_name``: the name of the hyper-parameter that sets how much
      the gate trusts (``"c"``, ``"beta"``, ``"n"``); used by
      :func:`~torchrl_aui.experiments.calibrate_threshold`.
    * ``strict``: the plan is trusted iff ``score < threshold`` (True) or
      ``score <= threshold`` (False), in the units of
      :meth:`threshold_from_score`.
    * ``needs_planner``: the gate re-projects through the planner's model and
      must be bound to it (:meth:`bind`).
    * ``initial_threshold``: where a threshold search of a gate spec starts
      (Experiment I and the calibration experiment pass it to
      :func:`~torchrl_aui.experiments.calibrate_threshold`), in the units of
      :attr:`threshold_name`.

    What a trainer, a calibration or a sweep needs to know about a gate is
    asked of the gate itself, never by its class or registry name:
    :meth:`on_model_update` (the model was refitted: a gate that learns from
    the model refits here, FSA does), :attr:`refits_on_model_update`,
    :attr:`initial_threshold` and :meth:`label` (the row label of a spec in
    tables and figures).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class Always(ReplanGate):
        ...     def trust(self, td, step):
        ...         return torch.ones_like(step, dtype=torch.bool), step.float()
        >>> td = TensorDict({
        ...     "is_init": torch.tensor([[True], [False], [False]]),
        ...     ("plan", "action"): torch.zeros(3, 4, 1),
        ...     ("plan", "step"): torch.tensor([[0], [1], [3]]),
        ... }, [3])
        >>> td = Always()(td)
        >>> td["gate", "replan"].squeeze(-1).tolist()  # reset, trusted, used up
        [True, False, True]
        >>> td["gate", "score"].squeeze(-1).tolist()
        [nan, 2.0, nan]
    """

    required: tuple[str, ...] = ()
    threshold_name: str = ""
    strict: bool = False
    needs_planner: bool = False
    initial_threshold: float = 1.0

    def __init__(self):
        super().__init__()
        self._keys = K.default_keys(*GATE_KEY_NAMES)
        self.reset_counters()

    # ----------------------------------------------------------- combinators
    def with_max_age(self, max_age: int | None) -> "ReplanGate":
        """This gate, replanning at the latest once a plan has been followed ``max_age`` steps.

        :class:`~torchrl_aui.gates.MaxAge`; ``None`` returns the gate itself.
        The spec parameter ``max_age`` of every gate builds it
        (``make_gate("fsa:c=0.9,max_age=15")``).

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_aui.gates import NSkip
            >>> td = TensorDict({("plan", "action"): torch.zeros(2, 8, 1),
            ...                  ("plan", "step"): torch.tensor([[1], [2]])}, [2])
            >>> NSkip(7).with_max_age(3)(td)["gate", "replan"].squeeze(-1).tolist()
            [False, True]
        """
        from .combinators import MaxAge

        return self if max_age is None else MaxAge(self, max_age)

    def with_budget(self, rate: float, **options) -> "ReplanGate":
        """This gate with its threshold moved to replan ``rate`` of the steps: :class:`~torchrl_aui.gates.Budget`."""
        from .combinators import Budget

        return Budget(self, rate, **options)

    def with_warmup(self, transitions: int) -> "ReplanGate":
        """PETS until a model fit has seen ``transitions`` transitions, then this gate: :class:`~torchrl_aui.gates.Warmup`."""
        from .combinators import Warmup

        return Warmup(self, transitions)

    @property
    def max_age(self) -> int | None:
        """The longest a plan is followed before a forced replan (``None``: until it is used up)."""
        return None

    @property
    def learns_online(self) -> bool:
        """Whether the gate's decisions depend on the episodes it has already run (a :class:`~torchrl_aui.gates.Budget`)."""
        return False

    def plan_limit(self, horizon: int) -> int:
        """Plans with a candidate index ``>=`` this replan by the shared rules; the horizon unless a combinator caps it."""
        return horizon

    def observe(self, td: TensorDictBase, decision: GateDecision) -> None:
        """Called by :meth:`decide` with every decision it takes; a no-op unless the gate learns online."""

    # ------------------------------------------------------------------ keys
    def set_keys(self, **kwargs: NestedKey) -> "ReplanGate":
        """Renames keys (names as in :attr:`keys`); returns the gate.

        Raises:
            KeyError: for a name that is not one of :attr:`keys`.
        """
        for name, key in kwargs.items():
            if name not in self._keys:
                raise KeyError(
                    f"{type(self).__name__}.set_keys: unknown key name {name!r}; "
                    f"valid names: {sorted(self._keys)}"
                )
            self._keys[name] = key
        return self

    @property
    def keys(self) -> dict[str, NestedKey]:
        """The key names and the tensordict keys they currently map to."""
        return dict(self._keys)

    @property
    def used_key_names(self) -> tuple[str, ...]:
        """Names of the keys this gate reads: the shared rules' and :attr:`required`."""
        names = ["is_init", "plan_action", "plan_step"]
        return tuple(dict.fromkeys(names + list(self.required)))

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self._keys[n] for n in self.used_key_names] + list(self.primer_specs()) + list(self.episode_specs())

    @property
    def out_keys(self) -> list[NestedKey]:
        return [self._keys["replan"], self._keys["score"]] + list(self.primer_specs()) + list(self.episode_specs())

    # ---------------------------------------------------------------- hooks
    def trust(self, td: TensorDictBase, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Whether each row may keep its plan, and the score behind the verdict.

        Called only for rows that have a plan with actions left and were not
        just reset.

        Args:
            td: a flat ``[N]`` tensordict holding the :attr:`required` entries
                and the gate's state of those rows. Write new state with
                ``td.set``, never in place (the tensors may be the caller's).
            step: ``[N]`` int64 candidate indices, ``1 <= step < H``: the
                transition just observed is plan step ``step - 1``.

        Returns:
            ``(trusted, score)``, ``[N]`` bool and ``[N]`` float.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement trust(td, step)")

    def primer_specs(self) -> dict[NestedKey, TensorSpec]:
        """Per-row state the gate keeps in the tensordict: ``{key: spec}``, spec shapes without batch dims."""
        return {}

    def episode_specs(self) -> dict[NestedKey, TensorSpec]:
        """Per-row state kept for a whole episode, through replans: ``{key: spec}``; none by default.

        :meth:`trust` reads it (zeros where absent), :meth:`observe` puts its
        next value in ``decision.state``, and the primer of
        :class:`~torchrl_aui.gated.GatedPlanner` zeroes it when the env resets.
        """
        return {}

    def bind(self, planner) -> "ReplanGate":
        """Lets the gate use the planner's components; a no-op unless :attr:`needs_planner`."""
        return self

    def on_model_update(self, model, data: TensorDictBase) -> None:
        """Called after the world model was (re)fitted; a no-op by default.

        A gate whose decisions depend on the model's errors refits here
        (:class:`~torchrl_aui.gates.FSA` recomputes its step-0 error sample).
        The online trainer calls it after every model fit with the most
        recent transitions; Experiment I calls it once with the pre-trained
        model and the planner-collected part of its training data.

        Args:
            model: the :class:`~torchrl_aui.models.ProbabilisticEnsemble`.
            data: a flat tensordict of transitions with ``"observation"``,
                ``"action"`` and ``("next", "observation")``.
        """

    @property
    def refits_on_model_update(self) -> bool:
        """Whether this gate's class overrides :meth:`on_model_update` (what the data given to it is matters)."""
        return type(self).on_model_update is not ReplanGate.on_model_update

    @classmethod
    def label(cls, name: str, params: dict) -> str:
        """The row label of the spec ``name:params`` in tables and figures.

        The default is the spec itself, ``name`` then ``,key=value`` per
        parameter; the paper's gates override it with the paper's labels
        (``NSKIP3``, ``FSA0.50``, ``FUT01β4``...). See
        :func:`~torchrl_aui.gates.gate_label`.
        """
        return name + "".join(f",{k}={v}" for k, v in params.items())

    def threshold_from_score(self, score: float) -> float:
        """The threshold value under which a row of this ``score`` sits exactly at the boundary.

        Identity by default (the score is in the threshold's units); a gate
        whose score is in other units (FSA: an error, threshold a percentile)
        maps it.
        """
        return float(score)

    @property
    def threshold(self) -> float:
        """The current value of the gate's :attr:`threshold_name` hyper-parameter."""
        return getattr(self, self.threshold_name)

    def reset_counters(self) -> None:
        """Zeroes :attr:`counters`: rows decided, rows evaluated by :meth:`trust`, ensemble rows a gate spent
        (``model_rows``) and their FLOPs (``flops``, rows times the ensemble's
        :attr:`~torchrl_aui.models.ProbabilisticEnsemble.flops_per_row`), seconds in :meth:`trust`."""
        self.counters = {"rows": 0, "evaluated": 0, "model_rows": 0, "flops": 0, "time": 0.0}

    # -------------------------------------------------------------- helpers
    def planned(self, td: TensorDictBase, name: str, index: torch.Tensor) -> torch.Tensor:
        """The per-step plan entry ``name`` ``[N, H, D]`` at plan index ``index`` ``[N]``: ``[N, D]``."""
        return gather_steps(td.get(self._keys[name]), index.unsqueeze(-1)).squeeze(-2)

    def executed(self, td: TensorDictBase, name: str, step: torch.Tensor) -> torch.Tensor:
        """The per-step plan entry ``name`` at the step just executed (``step - 1``): ``[N, D]``."""
        return self.planned(td, name, step - 1)

    # ------------------------------------------------------------- decision
    @torch.no_grad()
    def decide(self, td: TensorDictBase) -> GateDecision:
        """Applies the shared rules and :meth:`trust`; reads ``td`` without writing to it."""
        batch = td.batch_size
        n = td.numel()
        plan = td.get(self._keys["plan_action"], None)
        stored = td.get(self._keys["plan_step"], None)
        device = plan.device if plan is not None else td.device
        if plan is None or stored is None:
            horizon = 0
            forced = torch.ones(n, dtype=torch.bool, device=device)
            step = torch.zeros(n, dtype=torch.long, device=device)
        else:
            horizon = self._check_plan(plan, stored, batch)
            stored = stored.reshape(n).long()
            no_plan = stored < 0
            forced = no_plan.clone()
            step = torch.where(no_plan, torch.zeros_like(stored), stored + 1)
        is_init = td.get(self._keys["is_init"], None)
        if is_init is not None:
            if is_init.numel() != n:
                raise ValueError(
                    f"{type(self).__name__}: {self._keys['is_init']!r} has shape "
                    f"{tuple(is_init.shape)}, expected {(*batch, 1)}"
                )
            reset = is_init.reshape(n).to(device=device, dtype=torch.bool)
            forced = forced | reset
            step = step.masked_fill(reset, 0)
        forced = forced | (step >= self.plan_limit(horizon))
        trusted = torch.zeros(n, dtype=torch.bool, device=device)
        score = torch.full((n,), float("nan"), device=device)
        specs = self.primer_specs()
        episode = self.episode_specs()
        state = {}
        evaluate = ~forced
        any_eval = bool(evaluate.any())
        if any_eval:
            self._check_inputs(td, batch, horizon)
            rows = evaluate.nonzero().squeeze(-1)
            sub = td.select(*(self._keys[k] for k in self.required), *specs, *episode, strict=False).reshape(n)
            for key, spec in {**specs, **episode}.items():
                if key not in sub.keys(True):
                    sub.set(key, spec.zero((n,)).to(device))
            if rows.numel() < n:
                sub = sub[rows]
            start = time.perf_counter()
            ok, value = self.trust(sub, step[rows])
            self.counters["time"] += time.perf_counter() - start
            m = rows.numel()
            if tuple(ok.shape) != (m,) or tuple(value.shape) != (m,):
                raise ValueError(
                    f"{type(self).__name__}.trust must return two [{m}] tensors, got "
                    f"{tuple(ok.shape)} and {tuple(value.shape)}"
                )
            trusted[rows] = ok.to(torch.bool)
            score[rows] = value.to(score.dtype)
            self.counters["evaluated"] += m
        for key, spec in specs.items():
            zero = spec.zero((n,)).to(device)
            if any_eval:
                keep = trusted[rows]
                zero[rows[keep]] = sub.get(key)[keep].to(zero.dtype)
            state[key] = zero.reshape(*batch, *spec.shape)
        self.counters["rows"] += n
        decision = GateDecision(
            replan=(~trusted).reshape(*batch, 1),
            score=score.reshape(*batch, 1),
            step=step.reshape(*batch, 1),
            forced=forced.reshape(*batch, 1),
            state=state,
        )
        self.observe(td, decision)
        return decision

    def write(self, td: TensorDictBase, decision: GateDecision) -> TensorDictBase:
        """Writes ``decision`` (replan flag, score, state) to ``td``."""
        td.set(self._keys["replan"], decision.replan)
        td.set(self._keys["score"], decision.score)
        for key, value in decision.state.items():
            td.set(key, value)
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.write(tensordict, self.decide(tensordict))

    # ----------------------------------------------------------- validation
    def _check_plan(self, plan: torch.Tensor, stored: torch.Tensor, batch: torch.Size) -> int:
        nb = len(batch)
        if plan.ndim != nb + 2 or plan.shape[:nb] != batch:
            raise ValueError(
                f"{type(self).__name__}: {self._keys['plan_action']!r} must be [*batch, H, A] with "
                f"batch {tuple(batch)}, got {tuple(plan.shape)}"
            )
        if stored.numel() != batch.numel():
            raise ValueError(
                f"{type(self).__name__}: {self._keys['plan_step']!r} must be [*batch, 1] with "
                f"batch {tuple(batch)}, got {tuple(stored.shape)}"
            )
        return plan.shape[-2]

    def _check_inputs(self, td: TensorDictBase, batch: torch.Size, horizon: int) -> None:
        nb = len(batch)
        dims = {}
        for name in self.required:
            key = self._keys[name]
            value = td.get(key, None)
            if value is None:
                raise KeyError(
                    f"{type(self).__name__} needs {key!r} ({name!r}) but the tensordict has no such "
                    f"entry: the planner must write it (CEMPlanner does) and the gate's keys must "
                    f"match the planner's (set_keys)"
                )
            per_step = name in _PER_STEP
            want = nb + 2 if per_step else nb + 1
            if value.ndim != want or value.shape[:nb] != batch or (per_step and value.shape[nb] != horizon):
                layout = f"[*batch, {horizon}, D]" if per_step else "[*batch, D]"
                raise ValueError(
                    f"{type(self).__name__}: {key!r} ({name!r}) must be {layout} with batch "
                    f"{tuple(batch)}, got {tuple(value.shape)}"
                )
            dims[name] = value.shape[-1]
        for name in ("obs_loc", "obs_scale", "obs_model_scale"):
            if "observation" in dims and name in dims and dims[name] != dims["observation"]:
                raise ValueError(
                    f"{type(self).__name__}: {self._keys[name]!r} has {dims[name]} state dims but "
                    f"{self._keys['observation']!r} has {dims['observation']}"
                )

    def extra_repr(self) -> str:
        if not self.threshold_name:
            return ""
        return f"{self.threshold_name}={self.threshold}"


def gather_steps(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows of ``x [N, H, D]`` at plan indices ``index [N, L]``: ``[N, L, D]``."""
    return x.gather(1, index.unsqueeze(-1).expand(*index.shape, x.shape[-1]))


def level_label(name: str, params: dict, level: str = "c", fmt: str = ".2f") -> str:
    """``NAME`` and the ``level`` parameter (format ``fmt``; none if absent), then any other: ``FSA0.50,rule=gaussian``."""
    extra = "".join(f",{k}={v}" for k, v in params.items() if k != level)
    value = f"{float(params[level]):{fmt}}" if level in params else ""
    return f"{name.upper()}{value}{extra}"


def check_optional_count(name: str, value, owner: str) -> int | None:
    """``None``, or ``int(value)``; a ValueError unless it is a whole number >= 1 (not a bool)."""
    if value is None:
        return None
    whole = isinstance(value, (int, float)) and not isinstance(value, bool) and float(value).is_integer()
    if not (whole and value >= 1):
        raise ValueError(f"{owner}: {name} must be None or an integer >= 1, got {value!r}")
    return int(value)


def check_nonnegative(name: str, value: float, owner: str) -> float:
    """``float(value)``, or a ValueError unless it is a non-negative number (inf allowed)."""
    value = float(value)
    if not value >= 0.0:
        raise ValueError(f"{owner}: {name} must be >= 0, got {value}")
    return value
