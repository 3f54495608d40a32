"""The stateful planner wrapper: act upon the imagined plan until a gate asks to replan."""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, InitTracker, TensorDictPrimer

from . import keys as K
from .gates.gate import ReplanGate
from .planners.cem import check_finite_observation

__all__ = ["GatedPlanner", "Refresh", "GATE_STEPS", "GATE_REFRESH"]

GATE_STEPS: NestedKey = K.GATE_STEPS
"""Default key of the per-step run-length diagnostic written by :class:`GatedPlanner`."""

GATE_REFRESH: NestedKey = K.GATE_REFRESH
"""Default key of the per-step refresh flag written by a :class:`GatedPlanner` with a :class:`Refresh`."""


@dataclass(frozen=True)
class Refresh:
    """A third decision between keeping the plan and replanning: re-optimise the kept plan cheaply.

    Of the rows that the gated planner's gate trusts, those that ``gate``
    would replan are *refreshed*: ``planner``, a cheaper planner of the same
    class over the same model (e.g. iCEM with a small population and one
    iteration), plans them from their current state, warm-started from the
    kept plan shifted by the steps executed (and iCEM's kept elites), as a
    replan is. A refreshed row then acts on the new plan from its first
    step, so the gates judge it as a new plan (its age restarts, also for
    N-Skip). Rows that replan are never refreshed.

    Args:
        planner: the refresh planner: the gated planner's class, horizon,
            key names and model, fewer candidates or iterations.
        gate: which kept rows to refresh, e.g. ``NSkip(1)`` (every other
            step) or the gated planner's gate at a lower threshold; a gate
            that keeps no per-row state and does not learn online.
    """

    planner: object
    gate: ReplanGate


class GatedPlanner(TensorDictModuleBase):
    """A planner that replans only the batch rows its gate does not trust (Alg. 2 of the paper).

    The plan, its step index and its imagined distributions live in the
    tensordict (``("plan", ...)`` keys, see :mod:`torchrl_aui.keys`), so the
    module itself holds no episode state and works row by row in batched
    envs. At each call:

    1. the gate decides per row (reset, no plan, plan used up, or its own
       test) and writes ``("gate", "replan")`` and ``("gate", "score")``;
    2. the planner runs once, on the sub-batch of rows that replan only
       (``td[mask]``, merged back), warm-started from their stored plan
       shifted by ``stored step + 1``;
    3. every row executes ``plan.action[step]``, with ``step = 0`` on
       replanned rows and ``stored + 1`` elsewhere, written to
       ``("plan", "step")``.

    It also writes ``("gate", "steps_since_replan")`` ``[*B, 1]`` int64: the
    number of actions of the previous plan executed before this step's
    decision (0 after a reset). On replanning rows it is the length of the
    run that just ended, the paper's "depth of trajectory used".

    To run it in a collector or ``env.rollout``, the env needs the primer
    from :meth:`make_tensordict_primer` and an ``InitTracker``:
    :meth:`prepare_env` appends both.

    :attr:`counters` accumulates, since :meth:`reset_counters`: ``steps``
    (rows acted), ``replans`` (rows replanned), ``forced`` (of which by a
    shared rule), ``plan_calls`` and ``plan_rows`` (planner invocations and
    rows planned), ``plan_model_rows`` / ``gate_model_rows`` (ensemble
    forward rows spent planning / re-projecting in the gate),
    ``plan_flops`` / ``gate_flops`` (their FLOPs: rows times the ensemble's
    :attr:`~torchrl_aui.models.ProbabilisticEnsemble.flops_per_row`; 0 for a
    planner or gate without a ``"flops"`` counter), ``plan_time``,
    ``gate_time`` and ``time`` (seconds).

    With a :class:`Refresh`, rows the gate keeps may be refreshed instead:
    re-planned by a cheaper planner, warm-started from the kept plan. They
    are flagged in ``("gate", "refresh")`` and counted apart: ``refreshes``,
    ``refresh_calls``, ``refresh_model_rows``, ``refresh_flops`` and
    ``refresh_time`` (the refresh gate's own work is in ``gate_*``). Without
    one, nothing of it is written or counted.

    Args:
        planner: a :class:`~torchrl_aui.planners.CEMPlanner` (or an object
            with the same ``keys``, ``horizon``, ``counters``, ``action_key``,
            ``action_spec``, ``out_keys`` and ``make_tensordict_primer``).
        gate: a :class:`~torchrl_aui.gates.ReplanGate`; gates that re-project
            (FUT, BICHO) are bound to ``planner`` (one bound to another
            planner is refused).
        refresh: a :class:`Refresh`, or ``None`` (keep or replan only).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_aui.gates import NSkip
        >>> from torchrl_aui.models import ProbabilisticEnsemble
        >>> from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv
        >>> model = ProbabilisticEnsemble(2, 1, ensemble_size=2, hidden=8, num_layers=1)
        >>> env = EnsembleModelEnv(model, lambda o, a, n: -n.square().sum(-1), -torch.ones(1),
        ...                        torch.ones(1), particles=2)
        >>> planner = CEMPlanner(env, planning_horizon=5, population=8, elites=2, iterations=1)
        >>> policy = GatedPlanner(planner, NSkip(1))
        >>> td = TensorDict({"observation": torch.zeros(3, 2)}, [3])
        >>> steps = []
        >>> for t in range(4):
        ...     td = policy(td)
        ...     steps.append(td["plan", "step"].squeeze(-1).tolist())
        >>> steps
        [[0, 0, 0], [1, 1, 1], [0, 0, 0], [1, 1, 1]]
        >>> policy.counters["plan_calls"], policy.counters["replans"], policy.counters["steps"]
        (2, 6, 12)
    """

    def __init__(self, planner, gate: ReplanGate, refresh: Refresh | None = None):
        super().__init__()
        if not isinstance(gate, ReplanGate):
            raise TypeError(f"gate must be a ReplanGate, got {type(gate).__name__}")
        for attr in ("keys", "horizon", "counters", "action_key", "action_spec", "make_tensordict_primer"):
            if not hasattr(planner, attr):
                raise TypeError(
                    f"GatedPlanner needs a CEMPlanner-like planner (missing .{attr}), got "
                    f"{type(planner).__name__}"
                )
        self.planner = planner
        self.gate = gate
        self.refresh = refresh
        self._steps_key = K.DEFAULT_KEYS["steps"]
        self._refresh_key = K.DEFAULT_KEYS["refresh"]
        if refresh is not None:
            self._check_refresh(refresh)
        self._check_compatible()
        for g in self._gates():
            self._bind(g)
        if refresh is not None:
            self.refresh_planner = refresh.planner
            self.refresh_gate = refresh.gate
        self.reset_counters()

    def _bind(self, gate: ReplanGate) -> None:
        if gate.needs_planner:
            bound = getattr(gate, "planner", None)
            if bound is None:
                gate.bind(self.planner)
            elif bound is not self.planner:
                raise ValueError(
                    f"{type(gate).__name__} is bound to another planner than the one it gates; "
                    f"build it without planner= and GatedPlanner binds its own"
                )

    def _check_refresh(self, refresh: Refresh) -> None:
        if not isinstance(refresh, Refresh):
            raise TypeError(f"refresh must be a Refresh, got {type(refresh).__name__}")
        cheap, gate = refresh.planner, refresh.gate
        if not isinstance(gate, ReplanGate):
            raise TypeError(f"Refresh.gate must be a ReplanGate, got {type(gate).__name__}")
        if gate.primer_specs() or gate.episode_specs() or gate.learns_online:
            raise ValueError(f"Refresh.gate {type(gate).__name__} keeps per-row state or learns online; a "
                             f"refresh gate must do neither (N-Skip, Spread, FSA, CB, FUT, BICHO qualify)")
        if type(cheap) is not type(self.planner):
            raise TypeError(f"Refresh.planner must be a {type(self.planner).__name__} like the gated planner, "
                            f"got {type(cheap).__name__}")
        if cheap.horizon != self.planner.horizon or cheap.keys != self.planner.keys:
            raise ValueError("Refresh.planner must have the gated planner's horizon and key names")
        shapes = [{k: spec.shape for k, spec in p.make_tensordict_primer().primers.items(True, True)}
                  for p in (cheap, self.planner)]
        if shapes[0] != shapes[1]:
            raise ValueError(f"Refresh.planner must carry the same plan state as the gated planner (for iCEM as "
                             f"many kept elites, keep_elites * elites), got {shapes[0]} against {shapes[1]}")
        if getattr(cheap, "model", None) is not getattr(self.planner, "model", None):
            raise ValueError("Refresh.planner must plan over the gated planner's model (the same object)")

    # ------------------------------------------------------------------ keys
    def _check_compatible(self) -> None:
        """What the shared key names cannot guarantee: a planner and a gate renamed apart, and a gate
        reading an entry that this planner does not write."""
        pkeys, written = self.planner.keys, set(self.planner.out_keys)
        for gate in self._gates():
            gkeys = gate.keys
            for name in gate.used_key_names:
                if name in pkeys and pkeys[name] != gkeys[name]:
                    raise ValueError(
                        f"key mismatch for {name!r}: the planner uses {pkeys[name]!r} but "
                        f"{type(gate).__name__} reads {gkeys[name]!r}; rename both with "
                        f"GatedPlanner.set_keys({name}=...)"
                    )
            for name in gate.required:
                key = gkeys[name]
                if name != "observation" and key not in written:
                    raise ValueError(
                        f"{type(gate).__name__} needs {key!r} ({name!r}) but "
                        f"{type(self.planner).__name__} does not write it (its out_keys: "
                        f"{sorted(map(str, written))})"
                    )

    def _gates(self) -> tuple[ReplanGate, ...]:
        return (self.gate, *((self.refresh.gate,) if self.refresh is not None else ()))

    def _planners(self) -> tuple:
        return (self.planner, *((self.refresh.planner,) if self.refresh is not None else ()))

    def set_keys(self, **kwargs: NestedKey) -> "GatedPlanner":
        """Renames keys in the planner and the gate together.

        Names are the planner's and the gate's key names, plus ``steps`` for
        the run-length diagnostic and ``refresh`` for the refresh flag; a
        :class:`Refresh`'s planner and gate are renamed with them.
        """
        pkeys, gkeys = self.planner.keys, self.gate.keys
        for name, key in kwargs.items():
            if name in ("steps", "refresh"):
                setattr(self, f"_{name}_key", key)
                continue
            if name not in pkeys and name not in gkeys:
                raise KeyError(
                    f"GatedPlanner.set_keys: unknown key name {name!r}; valid names: "
                    f"{sorted(set(pkeys) | set(gkeys) | {'steps', 'refresh'})}"
                )
            for planner in self._planners():
                if name in planner.keys:
                    planner.set_keys(**{name: key})
            for gate in self._gates():
                if name in gate.keys:
                    gate.set_keys(**{name: key})
        self._check_compatible()
        return self

    @property
    def keys(self) -> dict[str, NestedKey]:
        """All key names in use: the planner's, the gate's, ``steps`` and ``refresh``."""
        return {**self.planner.keys, **self.gate.keys, "steps": self._steps_key, "refresh": self._refresh_key}

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(dict.fromkeys([k for m in (*self._planners(), *self._gates()) for k in m.in_keys]))

    @property
    def out_keys(self) -> list[NestedKey]:
        extra = [self._refresh_key] if self.refresh is not None else []
        return list(dict.fromkeys(list(self.planner.out_keys) + list(self.gate.out_keys)
                                  + [self._steps_key] + extra))

    # ----------------------------------------------------------------- state
    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer for the plan, its statistics and the gate's state.

        The plan step starts at ``H - 1`` ("plan used up"), so a row without
        a plan replans even where no ``InitTracker`` marks the reset.
        """
        specs = dict(self.planner.make_tensordict_primer().primers.items(True, True))
        specs.update(self.gate.primer_specs())
        specs.update(self.gate.episode_specs())
        step_key = self.planner.keys["plan_step"]
        defaults = {key: 0.0 for key in specs}
        defaults[step_key] = self.planner.horizon - 1
        return TensorDictPrimer(specs, default_value=defaults, expand_specs=True)

    def prepare_env(self, env: EnvBase) -> TransformedEnv:
        """Appends an ``InitTracker`` and :meth:`make_tensordict_primer` to ``env``, unless already there.

        A ``TransformedEnv`` is extended in place; any other env is wrapped. A
        primer already carrying the plan step counts as "there".
        Returns the env to give to the collector or to ``rollout``.
        """
        init_key = self.gate.keys["is_init"]
        if not isinstance(init_key, str):
            raise ValueError(f"InitTracker needs a string key, the gate's is_init key is {init_key!r}")
        if not isinstance(env, TransformedEnv):
            env = TransformedEnv(env)
        transforms = env.transform if isinstance(env.transform, Compose) else [env.transform]
        if not any(isinstance(t, InitTracker) and t.init_key == init_key for t in transforms):
            env.append_transform(InitTracker(init_key=init_key))
        primer = self.make_tensordict_primer()
        step_key = self.planner.keys["plan_step"]
        if not any(isinstance(t, TensorDictPrimer) and step_key in t.primers.keys(True, True)
                   for t in transforms):
            env.append_transform(primer)
        return env

    # ------------------------------------------------------------- counters
    def reset_counters(self) -> None:
        """Zeroes :attr:`counters`."""
        self.counters = {
            "steps": 0, "replans": 0, "forced": 0, "plan_calls": 0, "plan_rows": 0,
            "plan_model_rows": 0, "gate_model_rows": 0, "plan_time": 0.0, "gate_time": 0.0,
            "time": 0.0, "plan_flops": 0, "gate_flops": 0,
        }
        if self.refresh is not None:
            self.counters.update({"refreshes": 0, "refresh_calls": 0, "refresh_model_rows": 0,
                                  "refresh_flops": 0, "refresh_time": 0.0})

    @property
    def replan_rate(self) -> float:
        """Replanned rows over rows acted since :meth:`reset_counters` (NaN before any step)."""
        steps = self.counters["steps"]
        return self.counters["replans"] / steps if steps else float("nan")

    # --------------------------------------------------------------- acting
    def _decide(self, gate: ReplanGate, tensordict: TensorDictBase):
        """``gate``'s decision, its time and model work added to the ``gate_*`` counters."""
        start = time.perf_counter()
        rows, flops = gate.counters["model_rows"], gate.counters.get("flops", 0)
        decision = gate.decide(tensordict)
        c = self.counters
        c["gate_time"] += time.perf_counter() - start
        c["gate_model_rows"] += gate.counters["model_rows"] - rows
        c["gate_flops"] += gate.counters.get("flops", 0) - flops
        return decision

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
        decision = self._decide(self.gate, tensordict)
        self.gate.write(tensordict, decision)
        batch = tensordict.batch_size
        n = tensordict.numel()
        replan = decision.replan.reshape(n)
        renew = replan
        if self.refresh is not None:
            refresh = self._decide(self.refresh_gate, tensordict).replan.reshape(n) & ~replan
            tensordict.set(self._refresh_key, refresh.reshape(*batch, 1))
            renew = replan | refresh
        c = self.counters
        gate_done = time.perf_counter()
        num = int(replan.sum())
        if num:
            self._plan(self.planner, tensordict, replan, num, n, "plan")
        c["plan_time"] += time.perf_counter() - gate_done
        if self.refresh is not None:
            refresh_start = time.perf_counter()
            count = int(refresh.sum())
            if count:
                self._plan(self.refresh_planner, tensordict, refresh, count, n, "refresh")
            c["refreshes"] += count
            c["refresh_time"] += time.perf_counter() - refresh_start

        pkeys = self.planner.keys
        step = torch.where(renew, torch.zeros_like(replan, dtype=torch.long), decision.step.reshape(n))
        plan = tensordict.get(pkeys["plan_action"])
        H, A = plan.shape[-2:]
        action = plan.reshape(n, H, A).gather(1, step.view(n, 1, 1).expand(n, 1, A)).squeeze(1)
        action = self.planner.action_spec.project(action)
        tensordict.set(pkeys["plan_step"], step.reshape(*batch, 1))
        tensordict.set(self.planner.action_key, action.reshape(*batch, A))
        tensordict.set(self._steps_key, decision.step)
        c["steps"] += n
        c["replans"] += num
        c["forced"] += int(decision.forced.sum())
        c["time"] += time.perf_counter() - start
        return tensordict

    def _plan(self, planner, td: TensorDictBase, replan: torch.Tensor, num: int, n: int, level: str) -> None:
        """Runs ``planner`` on the rows of ``replan`` (``num`` of ``n``), counting its work as ``level``."""
        counters = planner.counters
        rows_before, flops_before = counters["model_rows"], counters.get("flops", 0)
        if num == n:
            planner(td)
        else:
            pkeys = planner.keys
            reads = (pkeys["observation"], pkeys["is_init"], *planner.state_keys)
            rows = replan.nonzero().squeeze(-1)
            obs = td.get(pkeys["observation"]).reshape(n, -1)
            check_finite_observation(obs, td.batch_size, pkeys["observation"], type(self).__name__, rows)
            part = planner(td.select(*reads, strict=False).reshape(n)[rows])
            for key in dict.fromkeys(planner.out_keys):
                value = part.get(key)
                full = td.get(key, None)
                if full is None:
                    full = value.new_zeros(n, *value.shape[1:])
                else:
                    full = full.reshape(n, *value.shape[1:]).clone()
                full[rows] = value.to(full.dtype)
                td.set(key, full.reshape(*td.batch_size, *value.shape[1:]))
        c = self.counters
        c[f"{level}_calls"] += 1
        if level == "plan":
            c["plan_rows"] += num
        c[f"{level}_model_rows"] += counters["model_rows"] - rows_before
        c[f"{level}_flops"] += counters.get("flops", 0) - flops_before
