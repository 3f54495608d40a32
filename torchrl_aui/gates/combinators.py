"""Gates made from gates: a plan-age cap, a warm-up schedule, a score probe and a replanning budget.

Each combinator is a :class:`GateWrapper`: a :class:`~torchrl_aui.gates.ReplanGate`
that shares its inner gate's keys, required entries, per-plan state,
planner binding and counters, and changes one thing. They work with every
gate and with each other (``Budget(MaxAge(FSA(0.9), 15), 0.2)``). The spec
parameters ``max_age``, ``warmup`` and ``budget`` of every gate build them
(:func:`~torchrl_aui.gates.make_gate`).
"""
from __future__ import annotations

import math
import numbers

import torch
from tensordict import TensorDictBase

from torchrl.data import Unbounded

from .gate import GateDecision, ReplanGate, check_optional_count

__all__ = ["GateWrapper", "MaxAge", "Warmup", "Probe", "Budget"]

MAX_LOG_STEP = 8.0
"""The largest ``|log|`` of the factor by which a budget corrects its threshold."""

FOLLOW = ("spending", "scores")
"""How a :class:`Budget` follows the model within an episode."""

FRESH_PRIOR = 4.0
"""With ``follow="scores"``, how many fresh-plan scores the trend between episodes counts as."""

GAIN = 5.0
"""The default gain of a budget's within-episode correction (``docs/gates.md``, "Budgets", says how it was chosen)."""


class GateWrapper(ReplanGate):
    """Base class of the combinators: behaves as ``gate`` except where a subclass overrides.

    The wrapper and the gate share one key map (``set_keys`` on either
    renames both) and one ``counters`` dict. The shared rules
    (:meth:`~torchrl_aui.gates.ReplanGate.plan_limit`), :meth:`trust`,
    :meth:`observe` and :meth:`on_model_update` go down the chain, so a
    combinator composes with any gate, a combinator included.

    Args:
        gate: the gate to wrap.
    """

    def __init__(self, gate: ReplanGate):
        if not isinstance(gate, ReplanGate):
            raise TypeError(f"{type(self).__name__} wraps a ReplanGate, got {type(gate).__name__}")
        super().__init__()
        self.gate = gate
        self._keys = gate._keys
        self.counters = gate.counters

    @property
    def required(self) -> tuple[str, ...]:
        return self.gate.required

    @property
    def needs_planner(self) -> bool:
        return self.gate.needs_planner

    @property
    def strict(self) -> bool:
        return self.gate.strict

    @property
    def threshold_name(self) -> str:
        return self.gate.threshold_name

    @property
    def initial_threshold(self) -> float:
        return self.gate.initial_threshold

    @property
    def threshold(self) -> float:
        return self.gate.threshold

    @property
    def planner(self):
        """The planner the innermost gate re-projects through (``None`` if unbound or not needed)."""
        return getattr(self.gate, "planner", None)

    @property
    def max_age(self) -> int | None:
        return self.gate.max_age

    @property
    def learns_online(self) -> bool:
        return self.gate.learns_online

    @property
    def refits_on_model_update(self) -> bool:
        return self.gate.refits_on_model_update

    @property
    def innermost(self) -> ReplanGate:
        """The gate at the bottom of the chain of combinators."""
        gate = self.gate
        while isinstance(gate, GateWrapper):
            gate = gate.gate
        return gate

    def trust(self, td, step):
        return self.gate.trust(td, step)

    def primer_specs(self):
        return self.gate.primer_specs()

    def episode_specs(self):
        return self.gate.episode_specs()

    def plan_limit(self, horizon: int) -> int:
        return self.gate.plan_limit(horizon)

    def observe(self, td: TensorDictBase, decision: GateDecision) -> None:
        self.gate.observe(td, decision)

    def bind(self, planner) -> "GateWrapper":
        self.gate.bind(planner)
        return self

    def on_model_update(self, model, data: TensorDictBase) -> None:
        self.gate.on_model_update(model, data)

    def threshold_from_score(self, score: float) -> float:
        return self.gate.threshold_from_score(score)

    def reset_counters(self) -> None:
        gate = self._modules.get("gate")
        if gate is None:
            return super().reset_counters()
        gate.reset_counters()
        self.counters = gate.counters

    def extra_repr(self) -> str:
        return ""


class MaxAge(GateWrapper):
    """``gate``, or N-Skip(``max_age - 1``), whichever replans first.

    A plan followed for ``max_age`` steps is replanned by the shared rules
    (a forced replan: ``gate`` is not asked and its score is NaN).

    Args:
        gate: the gate to cap.
        max_age: an integer ``>= 1``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.gates import NSkip
        >>> td = TensorDict({("plan", "action"): torch.zeros(3, 8, 1),
        ...                  ("plan", "step"): torch.tensor([[0], [1], [2]])}, [3])
        >>> MaxAge(NSkip(7), 2)(td)["gate", "replan"].squeeze(-1).tolist()
        [False, True, True]
    """

    def __init__(self, gate: ReplanGate, max_age: int):
        super().__init__(gate)
        value = check_optional_count("max_age", max_age, type(gate).__name__)
        if value is None:
            raise ValueError(f"MaxAge: max_age must be an integer >= 1, got {max_age!r}")
        self._max_age = value

    @property
    def max_age(self) -> int:
        inner = self.gate.max_age
        return self._max_age if inner is None else min(inner, self._max_age)

    def with_max_age(self, max_age: int | None) -> ReplanGate:
        """The same gate with another cap (``None``: none)."""
        return self.gate.with_max_age(max_age)

    def plan_limit(self, horizon: int) -> int:
        return min(self.gate.plan_limit(horizon), self._max_age)

    def extra_repr(self) -> str:
        return f"max_age={self._max_age}"


class Warmup(GateWrapper):
    """PETS (a forced replan at every step) until a model fit has seen ``transitions`` transitions, then ``gate``.

    The count is the largest ``data`` that
    :meth:`~torchrl_aui.gates.ReplanGate.on_model_update` has passed
    (the online trainer passes the last ``refit_window`` transitions, so
    ``transitions`` must not exceed ``refit_window``). It is saved with the
    gate's ``state_dict``, so a resumed run switches where the uninterrupted
    one did.

    Args:
        gate: the gate to use once warm.
        transitions: an integer ``>= 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.gates import NSkip
        >>> gate = Warmup(NSkip(3), 100)
        >>> td = TensorDict({("plan", "action"): torch.zeros(1, 8, 1), ("plan", "step"): torch.tensor([[0]])}, [1])
        >>> gate(td)["gate", "replan"].item()
        True
        >>> gate.on_model_update(None, TensorDict({}, [150]))
        >>> gate(td)["gate", "replan"].item()
        False
    """

    def __init__(self, gate: ReplanGate, transitions: int):
        super().__init__(gate)
        if isinstance(transitions, bool) or not isinstance(transitions, numbers.Integral) or transitions < 0:
            raise ValueError(f"Warmup: transitions must be an integer >= 0, got {transitions!r}")
        self.transitions = int(transitions)
        self.seen = 0

    @property
    def warm(self) -> bool:
        """Whether the warm-up is over."""
        return self.seen >= self.transitions

    @property
    def refits_on_model_update(self) -> bool:
        return True

    def plan_limit(self, horizon: int) -> int:
        return self.gate.plan_limit(horizon) if self.warm else 0

    def on_model_update(self, model, data: TensorDictBase) -> None:
        self.seen = max(self.seen, int(data.shape[0]))
        self.gate.on_model_update(model, data)

    def get_extra_state(self) -> dict:
        return {"seen": self.seen}

    def set_extra_state(self, state: dict) -> None:
        self.seen = int(state["seen"])

    def extra_repr(self) -> str:
        return f"transitions={self.transitions}, seen={self.seen}"


class Probe(GateWrapper):
    """Decides as ``gate``; every probe gate scores the same rows, recorded in :attr:`log`, not acted upon.

    :attr:`log` gets one ``(step, {name: score})`` per row that ``gate``
    judged, ``step`` being the candidate plan index. Probes that re-project
    are bound to the planner with ``gate``.

    Args:
        gate: the gate that decides.
        probes: ``{name: gate}``, the gates to score with.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.gates import NSkip, Spread
        >>> gate = Probe(NSkip(3), {"spread": Spread(1.0)})
        >>> td = TensorDict({("plan", "action"): torch.zeros(1, 4, 1), ("plan", "step"): torch.tensor([[0]]),
        ...                  ("plan", "obs", "scale"): torch.full((1, 4, 2), 0.3)}, [1])
        >>> gate(td)["gate", "replan"].item(), gate.log
        (False, [(1, {'spread': 0.42426...})])
    """

    def __init__(self, gate: ReplanGate, probes: dict[str, ReplanGate]):
        super().__init__(gate)
        self.probes = torch.nn.ModuleDict(probes)
        for probe in self.probes.values():
            probe.set_keys(**self._keys)
        self.log: list[tuple[int, dict[str, float]]] = []

    def set_keys(self, **kwargs) -> "Probe":
        """Renames the keys of the gate and of every probe."""
        super().set_keys(**kwargs)
        for probe in self.probes.values():
            probe.set_keys(**kwargs)
        return self

    @property
    def required(self) -> tuple[str, ...]:
        names = [*self.gate.required, *(n for g in self.probes.values() for n in g.required)]
        return tuple(dict.fromkeys(names))

    @property
    def needs_planner(self) -> bool:
        return self.gate.needs_planner or any(g.needs_planner for g in self.probes.values())

    def bind(self, planner) -> "Probe":
        for gate in [self.gate, *self.probes.values()]:
            if gate.needs_planner:
                gate.bind(planner)
        return self

    def trust(self, td, step):
        ok, score = self.gate.trust(td, step)
        readings = {name: gate.trust(td, step)[1].tolist() for name, gate in self.probes.items()}
        for row, age in enumerate(step.tolist()):
            self.log.append((age, {name: values[row] for name, values in readings.items()}))
        return ok, score


class Budget(GateWrapper):
    """Holds ``gate``'s replanning rate at ``rate`` of the steps, while the model and its scores change.

    ``gate`` scores every row as it always does; the budget trusts a row iff
    that score is at most a threshold of its own (below it, for a strict
    gate), in the score's units, whatever the gate's own threshold. The
    threshold is ``theta * exp(u)``:

    * ``theta`` is read off a *reference*, the last ``memory`` episodes: the
      score that would have replanned ``rate`` of their steps, forced
      replans included (:func:`~torchrl_aui.gates.calibrate.threshold_for_rate`). It
      changes only between episodes.
    * ``u`` follows the model within an episode. With ``follow="spending"``,
      ``u = drift + gain * (c - e) / (rate * T)``: ``c`` is what the row has
      spent of its ``rate * T`` replans and ``e`` what the reference had
      spent by the same step of its episode, scaled to the budget (online
      quantile tracking against the reference's spending profile, so that
      the allocation within an episode is not evened out). With
      ``follow="scores"``, ``u`` is how much larger, in log, this episode's
      fresh-plan scores (one step after a replan) are than the reference's
      over the same steps, blended with ``drift`` (worth
      :data:`FRESH_PRIOR` scores). ``drift`` is the trend of ``log theta``
      between episodes (weight ``trend``): a learning model's scores shrink
      every episode. ``|u| <= 8`` (:data:`MAX_LOG_STEP`), and only positive
      thresholds are corrected.

    With ``slack``, the rate is also held by construction: a row keeps its
    plan once one more replan, plus those that using up plans would force
    in the rest of the episode, would pass ``floor((rate + slack) * T)``
    replans (the base class's forced replans still happen), and it replans
    once the steps left equal the replans it owes to ``ceil((rate - slack) *
    T)``. An episode of ``T`` steps then ends within ``slack`` of the
    target, give or take ``1 / T``, while ``(rate + slack) * plan_limit >=
    1``. ``T`` is the reference's episode length. Where it binds this
    overrides the threshold: the last steps of a row that spent too little
    are all replans, whatever their scores.

    In the first episode the reference is the open episode itself, without
    ``u`` or ``slack``, and until it holds ``min_scores`` scores the gate's
    own verdict decides. An episode runs from one reset of the batch's first row
    (``is_init``) to the next; an episode of a single call (a collector's
    probe) is dropped.

    Each row's counts in its episode are tensordict entries
    (:meth:`episode_specs`, zeroed by the primer on reset). The reference,
    ``drift`` and :attr:`history` (per episode: rate, ``theta``, ``drift``)
    are module state shared by the rows of a batch: extra state, saved by
    ``state_dict`` but not a buffer, so a collector's weight update leaves
    it alone, and each process of a multi-process collector holds its own.
    ``docs/gates.md`` ("Budgets") has the measurements.

    Args:
        gate: a thresholded gate (its score rises as the plan is trusted less).
        rate: the target fraction of steps that replan, in ``(0, 1]``.
        memory: how many past episodes make the reference (``>= 1``).
        gain: gain of the within-episode correction, ``>= 0`` (0: one
            threshold per episode): a row one replan ahead of its profile
            raises its threshold by a factor ``exp(gain / (rate * T))``.
        trend: the weight of the last episode in ``drift``, in ``[0, 1]``
            (0: no trend).
        follow: how the threshold follows the model within an episode,
            ``"spending"`` (against the reference's spending profile) or
            ``"scores"`` (the fresh-plan scores against the reference's).
        min_scores: the fewest scores a threshold is read from.
        slack: ``None`` (default) or the largest distance, in ``[0, rate]``,
            of a row's episode rate from ``rate`` (see above).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.gates import Spread
        >>> gate = Budget(Spread(tau=1.0), rate=0.5, min_scores=4)
        >>> scale = torch.linspace(0.1, 1.0, 10).view(1, 10, 1)
        >>> td = TensorDict({("plan", "action"): torch.zeros(1, 10, 1), ("plan", "obs", "scale"): scale}, [1])
        >>> for episode in range(3):
        ...     for t in range(8):
        ...         td["is_init"], td["plan", "step"] = torch.tensor([[t == 0]]), torch.tensor([[t]])
        ...         td = gate(td)
        >>> [round(h["rate"], 3) for h in gate.history]
        [0.5, 0.5]
    """

    def __init__(self, gate: ReplanGate, rate: float, *, memory: int = 1, gain: float = GAIN,
                 trend: float = 0.5, follow: str = "spending", min_scores: int = 10, slack: float | None = None):
        super().__init__(gate)
        rate = float(rate)
        if not 0.0 < rate <= 1.0:
            raise ValueError(f"Budget: rate is a fraction of steps in (0, 1], got {rate}")
        if slack is not None:
            slack = _nonnegative("slack", slack)
            if slack > rate:
                raise ValueError(f"Budget: slack must be in [0, rate={rate}], got {slack}")
        self.slack = slack
        self._limit: int | None = None
        for name, value in (("memory", memory), ("min_scores", min_scores)):
            if check_optional_count(name, value, "Budget") is None:
                raise ValueError(f"Budget: {name} must be an integer >= 1, got None")
        self.gain = _nonnegative("gain", gain)
        self.trend = float(trend)
        if not 0.0 <= self.trend <= 1.0:
            raise ValueError(f"Budget: trend must be in [0, 1], got {trend}")
        if follow not in FOLLOW:
            raise ValueError(f"Budget: follow must be one of {FOLLOW}, got {follow!r}")
        self.rate, self.memory, self.min_scores, self.follow = rate, int(memory), int(min_scores), follow
        self.drift = 0.0
        self.history: list[dict] = []
        self._past: list[dict] = []
        self._open = _Episode()
        self._ref: _Reference | None = None

    @property
    def learns_online(self) -> bool:
        return True

    @property
    def threshold_name(self) -> str:
        return ""

    @property
    def theta(self) -> float | None:
        """The reference's threshold for ``rate``, before the correction (``None`` before there is a reference)."""
        ref = self._reference()
        if ref is None:
            return None
        return float(ref.thresholds(torch.tensor([self.rate], dtype=torch.float64), self.strict)[0])

    def episode_specs(self):
        specs = dict(self.gate.episode_specs())
        for name in ("episode_steps", "episode_replans", "episode_fresh"):
            specs[self._keys[name]] = Unbounded(shape=(1,), dtype=torch.int64)
        specs[self._keys["episode_fresh_log"]] = Unbounded(shape=(1,), dtype=torch.float64)
        return specs

    def trust(self, td, step):
        ok, score = self.gate.trust(td, step)
        ref = self._reference()
        if ref is None:
            return ok, score
        theta = ref.thresholds(torch.full(score.shape, self.rate, dtype=torch.float64), self.strict)
        if self._ref is not None:
            steps = td.get(self._keys["episode_steps"]).reshape(-1).to("cpu")
            if self.follow == "spending":
                spent = td.get(self._keys["episode_replans"]).reshape(-1).to("cpu", torch.float64)
                budget = self.rate * ref.length
                u = self.drift + self.gain * (spent - budget * ref.share_before(steps)) / budget
            else:
                total = td.get(self._keys["episode_fresh_log"]).reshape(-1).to("cpu", torch.float64)
                count = td.get(self._keys["episode_fresh"]).reshape(-1).to("cpu", torch.float64)
                fresh, log_score = _fresh_log_scores(step.to("cpu"), score.to("cpu"))
                total, count = total + log_score, count + fresh.double()
                shift = total / count.clamp_min(1.0) - ref.fresh_mean_before(steps + 1)
                shift = torch.where(count > 0, shift, torch.zeros_like(shift))
                u = (FRESH_PRIOR * self.drift + count * shift) / (FRESH_PRIOR + count)
            theta = torch.where(theta > 0, theta * u.clamp(-MAX_LOG_STEP, MAX_LOG_STEP).exp(), theta)
        theta = theta.to(score)
        keep = (score < theta) if self.strict else (score <= theta)
        if self.slack is not None and self._ref is not None:
            keep = self._hold(td, keep, ref.length)
        return keep, score

    def _hold(self, td, keep: torch.Tensor, length: int) -> torch.Tensor:
        """``keep`` with the ``slack`` bounds applied to each row's spending in its episode of ``length`` steps."""
        steps = td.get(self._keys["episode_steps"]).reshape(keep.shape).to(keep.device)
        spent = td.get(self._keys["episode_replans"]).reshape(keep.shape).to(keep.device)
        limit = self._limit or length
        most = math.floor((self.rate + self.slack) * length + 1e-9)
        least = math.ceil((self.rate - self.slack) * length - 1e-9)
        left = length - steps
        then_forced = torch.div((left - limit).clamp_min(0) + limit - 1, limit, rounding_mode="floor")
        keep = keep | (spent + 1 + then_forced > most)
        return keep & ~(left <= least - spent)

    def observe(self, td: TensorDictBase, decision: GateDecision) -> None:
        self.gate.observe(td, decision)
        plan = td.get(self._keys["plan_action"], None)
        if plan is not None:
            self._limit = self.plan_limit(plan.shape[-2])
        is_init = td.get(self._keys["is_init"], None)
        if is_init is None:
            raise KeyError(f"Budget needs {self._keys['is_init']!r} to tell episodes apart: append torchrl's "
                           f"InitTracker to the env (GatedPlanner.prepare_env does)")
        reset = is_init.reshape(-1).to(torch.bool)
        if bool(reset[0]) and self._open.calls:
            self._close()
        steps, spent, fresh_n = (_entry(td, self._keys[name], reset)
                                 for name in ("episode_steps", "episode_replans", "episode_fresh"))
        fresh_log = _entry(td, self._keys["episode_fresh_log"], reset, torch.float64)
        replan, score = decision.replan.reshape(-1), decision.score.reshape(-1)
        fresh, log_score = _fresh_log_scores(decision.step.reshape(-1), score)
        self._open.add(score, decision.forced.reshape(-1), replan, steps, log_score, fresh)
        shape = decision.replan.shape
        state = decision.state
        state[self._keys["episode_steps"]] = (steps + 1).reshape(shape)
        state[self._keys["episode_replans"]] = (spent + replan.to(spent.device, torch.long)).reshape(shape)
        state[self._keys["episode_fresh"]] = (fresh_n + fresh.to(fresh_n.device, torch.long)).reshape(shape)
        state[self._keys["episode_fresh_log"]] = (fresh_log + log_score.to(fresh_log.device)).reshape(shape)

    def _reference(self) -> "_Reference | None":
        """The past episodes, or with the open one while they hold fewer than ``min_scores`` scores."""
        if self._ref is not None:
            return self._ref
        if sum(e["scores"].numel() for e in self._past) >= self.min_scores:
            self._ref = _Reference(self._past)
            return self._ref
        ref = _Reference([*self._past, self._open.packed()])
        return ref if ref.scores.numel() >= self.min_scores else None

    def _close(self) -> None:
        """Ends the open episode: the episode in :attr:`history`, ``drift``, the new reference.

        An episode of one call is dropped: a collector calls its policy once
        on a reset to learn its outputs.
        """
        if self._open.calls == 1:
            self._open = _Episode()
            return
        episode = self._open.packed()
        old = self.theta
        self.history.append({"rate": episode["replans"] / episode["steps"], "steps": episode["steps"],
                             "theta": old, "drift": self.drift})
        self._past = (self._past + [episode])[-self.memory:]
        self._open, self._ref = _Episode(), None
        new = self.theta
        if old is not None and new is not None and old > 0 and new > 0:
            step = min(max(math.log(new / old), -MAX_LOG_STEP), MAX_LOG_STEP)
            self.drift += self.trend * (step - self.drift)

    def get_extra_state(self) -> dict:
        return {"drift": self.drift, "history": list(self.history), "past": list(self._past),
                "open": self._open.packed(), "limit": self._limit}

    def set_extra_state(self, state: dict) -> None:
        self.drift = float(state["drift"])
        self.history = [dict(h) for h in state["history"]]
        self._past = [dict(e) for e in state["past"]]
        self._open, self._ref = _Episode.from_packed(state["open"]), None
        self._limit = state.get("limit")

    def extra_repr(self) -> str:
        slack = "" if self.slack is None else f", slack={self.slack}"
        return (f"rate={self.rate}, memory={self.memory}, gain={self.gain}, trend={self.trend}, "
                f"follow={self.follow!r}{slack}")


def _nonnegative(name: str, value: float) -> float:
    value = float(value)
    if not value >= 0.0:
        raise ValueError(f"Budget: {name} must be >= 0, got {value}")
    return value


def _fresh_log_scores(step: torch.Tensor, score: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Which rows judge a fresh plan (one step old, a positive score), and their log scores (0 elsewhere)."""
    fresh = (step == 1) & (score > 0)
    return fresh, torch.where(fresh, score.double().clamp_min(1e-300).log(), 0.0)


def _entry(td: TensorDictBase, key, reset: torch.Tensor, dtype=torch.long) -> torch.Tensor:
    """The per-row episode entry ``key`` (``[N]``), 0 where absent or where the row was just reset."""
    value = td.get(key, None)
    n = reset.numel()
    if value is None:
        return torch.zeros(n, dtype=dtype, device=reset.device)
    return value.reshape(n).to(dtype).masked_fill(reset.to(value.device), 0)


class _Episode:
    """What a budget records of the open episode: scores, forced replans, and replans by step of the episode."""

    def __init__(self):
        self.scores: list[torch.Tensor] = []
        self.forced = self.steps = self.replans = self.calls = 0
        self.by_step = torch.zeros(0, dtype=torch.float64)
        self.rows = torch.zeros(0, dtype=torch.float64)
        self.fresh_log = torch.zeros(0, dtype=torch.float64)
        self.fresh = torch.zeros(0, dtype=torch.float64)

    def add(self, score: torch.Tensor, forced: torch.Tensor, replan: torch.Tensor, step: torch.Tensor,
            log_score: torch.Tensor, fresh: torch.Tensor) -> None:
        """One call's decisions; ``step`` is each row's step of its episode, ``fresh`` its plan is one step old."""
        self.scores.append(score[~torch.isnan(score)].detach().to("cpu", torch.float64))
        self.forced += int(forced.sum())
        self.steps += score.numel()
        self.calls += 1
        self.replans += int(replan.sum())
        step = step.to("cpu")
        size = int(step.max()) + 1
        if size > self.rows.numel():
            pad = torch.zeros(size - self.rows.numel(), dtype=torch.float64)
            self.by_step, self.rows = torch.cat([self.by_step, pad]), torch.cat([self.rows, pad])
            self.fresh_log, self.fresh = torch.cat([self.fresh_log, pad]), torch.cat([self.fresh, pad])
        self.by_step.index_add_(0, step, replan.to("cpu", torch.float64))
        self.rows.index_add_(0, step, torch.ones_like(step, dtype=torch.float64))
        self.fresh_log.index_add_(0, step, log_score.to("cpu", torch.float64))
        self.fresh.index_add_(0, step, fresh.to("cpu", torch.float64))

    def packed(self) -> dict:
        scores = torch.cat(self.scores) if self.scores else torch.zeros(0, dtype=torch.float64)
        return {"scores": scores, "forced": self.forced, "steps": self.steps, "replans": self.replans,
                "calls": self.calls, "by_step": self.by_step.clone(), "rows": self.rows.clone(),
                "fresh_log": self.fresh_log.clone(), "fresh": self.fresh.clone()}

    @classmethod
    def from_packed(cls, packed: dict) -> "_Episode":
        episode = cls()
        episode.scores = [packed["scores"]]
        episode.forced, episode.steps, episode.replans = packed["forced"], packed["steps"], packed["replans"]
        episode.calls = packed["calls"]
        episode.by_step, episode.rows = packed["by_step"].clone(), packed["rows"].clone()
        episode.fresh_log, episode.fresh = packed["fresh_log"].clone(), packed["fresh"].clone()
        return episode


class _Reference:
    """The episodes a budget reads its thresholds from: sorted scores, forced count, and the spending profile."""

    def __init__(self, episodes: list[dict]):
        self.scores = torch.cat([e["scores"] for e in episodes]).sort().values
        self.forced = sum(e["forced"] for e in episodes)
        self.steps = sum(e["steps"] for e in episodes)
        size = max(e["rows"].numel() for e in episodes)
        by_step, rows, fresh_log, fresh = (torch.zeros(size, dtype=torch.float64) for _ in range(4))
        for e in episodes:
            k = e["rows"].numel()
            by_step[:k] += e["by_step"]
            rows[:k] += e["rows"]
            fresh_log[:k] += e["fresh_log"]
            fresh[:k] += e["fresh"]
        zero = torch.zeros(1, dtype=torch.float64)
        self._fresh_log = torch.cat([zero, fresh_log.cumsum(0)])
        self._fresh = torch.cat([zero, fresh.cumsum(0)])
        self.length = size
        mean = by_step / rows.clamp_min(1.0)
        cumulative = torch.cat([torch.zeros(1, dtype=torch.float64), mean.cumsum(0)])
        total = float(cumulative[-1])
        flat = torch.arange(size + 1, dtype=torch.float64) / max(size, 1)
        self._share = cumulative / total if total > 0 else flat

    def fresh_mean_before(self, step: torch.Tensor) -> torch.Tensor:
        """The mean log score of the reference's fresh plans before episode step ``step`` (all of them where it
        has none so early)."""
        step = step.clamp(0, self.length)
        total, count = self._fresh_log[step], self._fresh[step]
        overall = self._fresh_log[-1] / self._fresh[-1].clamp_min(1.0)
        return torch.where(count > 0, total / count.clamp_min(1.0), overall)

    def share_before(self, step: torch.Tensor) -> torch.Tensor:
        """The share of an episode's replans that the reference made before episode step ``step`` (``[N]``)."""
        return self._share[step.clamp(0, self.length)]

    def thresholds(self, level: torch.Tensor, strict: bool) -> torch.Tensor:
        """The score threshold that replans a fraction ``level`` (``[N]``) of the reference's steps: ``[N]``."""
        s, m = self.scores, self.scores.numel()
        want = torch.round(level * self.steps) - self.forced
        index = (m - want - 1).clamp(0, m - 1).long()
        theta = s[index]
        if strict:
            theta = torch.where(want > 0, torch.nextafter(theta, torch.full_like(theta, math.inf)), theta)
            theta = torch.where(want <= 0, torch.nextafter(s[-1:].expand_as(theta), torch.full_like(theta, math.inf)),
                                theta)
            theta = torch.where(want >= m, s[:1].expand_as(theta), theta)
        else:
            theta = torch.where(want >= m, torch.nextafter(s[:1].expand_as(theta), torch.full_like(theta, -math.inf)),
                                theta)
        return theta
