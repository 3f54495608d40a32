"""The stateful planner wrapper: act upon the imagined plan until a gate asks to replan."""
from __future__ import annotations

import time

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, InitTracker, TensorDictPrimer

from . import keys as K
from .gates.gate import ReplanGate
from .planners.cem import check_finite_observation

__all__ = ["GatedPlanner", "GATE_STEPS"]

GATE_STEPS: NestedKey = K.GATE_STEPS
"""Default key of the per-step run-length diagnostic written by :class:`GatedPlanner`."""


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

    Args:
        planner: a :class:`~torchrl_aui.planners.CEMPlanner` (or an object
            with the same ``keys``, ``horizon``, ``counters``, ``action_key``,
            ``action_spec``, ``out_keys`` and ``make_tensordict_primer``).
        gate: a :class:`~torchrl_aui.gates.ReplanGate`; gates that re-project
            (FUT, BICHO) are bound to ``planner`` (one bound to another
            planner is refused).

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

    def __init__(self, planner, gate: ReplanGate):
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
        self._steps_key = K.DEFAULT_KEYS["steps"]
        self._check_compatible()
        if gate.needs_planner:
            bound = getattr(gate, "planner", None)
            if bound is None:
                gate.bind(planner)
            elif bound is not planner:
                raise ValueError(
                    f"{type(gate).__name__} is bound to another planner than the one it gates; "
                    f"build it without planner= and GatedPlanner binds its own"
                )
        self.reset_counters()

    # ------------------------------------------------------------------ keys
    def _check_compatible(self) -> None:
        """What the shared key names cannot guarantee: a planner and a gate renamed apart, and a gate
        reading an entry that this planner does not write."""
        pkeys, gkeys = self.planner.keys, self.gate.keys
        for name in self.gate.used_key_names:
            if name in pkeys and pkeys[name] != gkeys[name]:
                raise ValueError(
                    f"key mismatch for {name!r}: the planner uses {pkeys[name]!r} but "
                    f"{type(self.gate).__name__} reads {gkeys[name]!r}; rename both with "
                    f"GatedPlanner.set_keys({name}=...)"
                )
        written = set(self.planner.out_keys)
        for name in self.gate.required:
            key = gkeys[name]
            if name != "observation" and key not in written:
                raise ValueError(
                    f"{type(self.gate).__name__} needs {key!r} ({name!r}) but "
                    f"{type(self.planner).__name__} does not write it (its out_keys: "
                    f"{sorted(map(str, written))})"
                )

    def set_keys(self, **kwargs: NestedKey) -> "GatedPlanner":
        """Renames keys in the planner and the gate together.

        Names are the planner's and the gate's key names, plus ``steps`` for
        the run-length diagnostic.
        """
        pkeys, gkeys = self.planner.keys, self.gate.keys
        for name, key in kwargs.items():
            if name == "steps":
                self._steps_key = key
                continue
            if name not in pkeys and name not in gkeys:
                raise KeyError(
                    f"GatedPlanner.set_keys: unknown key name {name!r}; valid names: "
                    f"{sorted(set(pkeys) | set(gkeys) | {'steps'})}"
                )
            if name in pkeys:
                self.planner.set_keys(**{name: key})
            if name in gkeys:
                self.gate.set_keys(**{name: key})
        self._check_compatible()
        return self

    @property
    def keys(self) -> dict[str, NestedKey]:
        """All key names in use: the planner's, the gate's, and ``steps``."""
        return {**self.planner.keys, **self.gate.keys, "steps": self._steps_key}

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(dict.fromkeys(list(self.planner.in_keys) + list(self.gate.in_keys)))

    @property
    def out_keys(self) -> list[NestedKey]:
        return list(dict.fromkeys(list(self.planner.out_keys) + list(self.gate.out_keys)
                                  + [self._steps_key]))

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

    @property
    def replan_rate(self) -> float:
        """Replanned rows over rows acted since :meth:`reset_counters` (NaN before any step)."""
        steps = self.counters["steps"]
        return self.counters["replans"] / steps if steps else float("nan")

    # --------------------------------------------------------------- acting
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        start = time.perf_counter()
        gate_rows, gate_flops = self.gate.counters["model_rows"], self.gate.counters.get("flops", 0)
        decision = self.gate.decide(tensordict)
        self.gate.write(tensordict, decision)
        gate_done = time.perf_counter()
        c = self.counters
        c["gate_time"] += gate_done - start
        c["gate_model_rows"] += self.gate.counters["model_rows"] - gate_rows
        c["gate_flops"] += self.gate.counters.get("flops", 0) - gate_flops

        batch = tensordict.batch_size
        n = tensordict.numel()
        replan = decision.replan.reshape(n)
        num = int(replan.sum())
        if num:
            self._replan(tensordict, replan, num, n)
        c["plan_time"] += time.perf_counter() - gate_done

        pkeys = self.planner.keys
        step = torch.where(replan, torch.zeros_like(replan, dtype=torch.long), decision.step.reshape(n))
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

    def _replan(self, td: TensorDictBase, replan: torch.Tensor, num: int, n: int) -> None:
        planner = self.planner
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
        self.counters["plan_calls"] += 1
        self.counters["plan_rows"] += num
        self.counters["plan_model_rows"] += counters["model_rows"] - rows_before
        self.counters["plan_flops"] += counters.get("flops", 0) - flops_before
