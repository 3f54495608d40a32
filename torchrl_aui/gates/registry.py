"""Gates by name, for command lines and experiment sweeps.

A gate spec is ``name`` or ``name:param=value,param=value``, e.g.
``nskip:n=3``, ``fsa:c=0.5``, ``cb:c=0.5``, ``fut:beta=4,lookahead=1``,
``bicho:beta=64,lookahead=10``, ``gap:beta=0.5,lookahead=25``,
``spread:tau=0.1``. ``baseline`` is PETS (``nskip:n=0``). Values are read
as integers, then floats, then text (``true``/``false`` are booleans,
``none`` is ``None``); :func:`make_gate` checks them against the gate's
constructor and names the gate, the parameter and the value it refuses.

Every gate also takes the parameters of the combinators
(:mod:`~torchrl_aui.gates.combinators`): ``max_age=k``
(:class:`~torchrl_aui.gates.MaxAge`), ``warmup=transitions``
(:class:`~torchrl_aui.gates.Warmup`) and ``budget=rate``
(:class:`~torchrl_aui.gates.Budget`) with its options ``budget_<option>``
(``budget_gain=5``, ``budget_follow=scores``...). The gate's threshold is
then only where the budget starts, and may be left out:
``spread:budget=0.15``. They wrap in that order, the budget outermost.
"""
from __future__ import annotations

import inspect

from .gate import ReplanGate
from .bicho import BICHO
from .combinators import Budget, GateWrapper, MaxAge, Warmup
from .cb import CB
from .fsa import FSA
from .fut import FUT
from .n_skip import NSkip
from .return_gap import ReturnGap
from .spread import Spread

__all__ = ["GATES", "register_gate", "make_gate", "parse_gate_spec", "parse_value", "gate_label", "describe_gate"]

_NUMERIC = {"int": "an integer", "float": "a number"}

GATES: dict[str, type[ReplanGate]] = {"nskip": NSkip, "fsa": FSA, "cb": CB, "fut": FUT, "bicho": BICHO,
                                    "gap": ReturnGap, "spread": Spread}


def register_gate(name: str, cls: type[ReplanGate]) -> type[ReplanGate]:
    """Makes ``cls`` available to :func:`make_gate` under ``name``."""
    if not (isinstance(cls, type) and issubclass(cls, ReplanGate)):
        raise TypeError(f"{cls!r} is not a ReplanGate subclass")
    GATES[name.lower()] = cls
    return cls


def parse_value(text: str):
    """A spec value: an integer, else a float, else the text; ``true``/``false`` are booleans.

    Examples:
        >>> parse_value("3"), parse_value("0.5"), parse_value("True"), parse_value("model")
        (3, 0.5, True, 'model')
    """
    words = {"true": True, "false": False}
    if text.lower() in words:
        return words[text.lower()]
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_gate_spec(spec: str) -> tuple[str, dict]:
    """``"fut:beta=4,lookahead=1"`` -> ``("fut", {"beta": 4, "lookahead": 1})``.

    Examples:
        >>> parse_gate_spec("fut:beta=0.5,lookahead=1")
        ('fut', {'beta': 0.5, 'lookahead': 1})
        >>> parse_gate_spec("gap:beta=1,lookahead=10,two_sided=true")
        ('gap', {'beta': 1, 'lookahead': 10, 'two_sided': True})
        >>> parse_gate_spec("baseline")
        ('nskip', {'n': 0})
    """
    name, _, rest = spec.strip().partition(":")
    name = name.lower()
    if name == "baseline":
        return "nskip", {"n": 0}
    params = {}
    for item in filter(None, rest.split(",")):
        key, eq, val = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"gate spec {spec!r}: expected param=value, got {item!r}")
        if key in params:
            raise ValueError(f"gate spec {spec!r}: parameter {key!r} is given twice")
        params[key] = parse_value(val.strip())
    return name, params


def make_gate(spec: str | tuple[str, dict], **overrides) -> ReplanGate:
    """Builds a gate from a spec string or ``(name, params)``.

    Every error names the spec, the gate and the parameter.

    Raises:
        KeyError: unknown gate name (lists the known ones).
        TypeError: a parameter the gate does not take, or a required one
            missing (lists the ones it takes).
        ValueError: a value the gate refuses: text where it takes a number,
            or out of its range (the gate's own check, e.g. a negative
            ``beta``).

    Examples:
        >>> make_gate("fut:beta=abc,lookahead=1")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: gate spec 'fut:beta=abc,lookahead=1': gate 'fut', parameter 'beta' must be a number, got 'abc'; 'fut' takes beta (float), lookahead (int), ...
    """
    name, params = parse_gate_spec(spec) if isinstance(spec, str) else (spec[0].lower(), dict(spec[1]))
    text = spec if isinstance(spec, str) else _spec_text(name, params)
    if name not in GATES:
        raise KeyError(f"unknown gate {name!r}; known gates: {sorted(GATES) + ['baseline']}")
    cls = GATES[name]
    params.update(overrides)
    wrap = {k: params.pop(k) for k in COMBINATOR_PARAMS if k in params}
    if "budget" in wrap and cls.threshold_name and cls.threshold_name not in params:
        params[cls.threshold_name] = cls.initial_threshold
    if "budget" not in wrap and any(k.startswith("budget_") for k in wrap):
        raise TypeError(f"gate spec {text!r}: {sorted(k for k in wrap if k.startswith('budget_'))} "
                        f"need budget=<rate>")
    init = _init_params(cls)
    types = _param_types(init)
    accepted = list(types)
    takes = (", ".join(f"{k} ({t})" if t else k for k, t in types.items())
             + ", and, every gate, " + ", ".join(COMBINATOR_PARAMS))
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise TypeError(f"gate spec {text!r}: gate {name!r} takes {accepted} and, as every gate, "
                        f"{list(COMBINATOR_PARAMS)}, got unknown {unknown}")
    missing = [p.name for p in init if p.default is inspect.Parameter.empty and p.name not in params]
    if missing:
        raise TypeError(f"gate spec {text!r}: gate {name!r} needs {missing}; it takes {takes}")
    for key, value in params.items():
        kind = types[key].replace(" | None", "")
        if isinstance(value, str) and value.lower() == "none" and types[key].endswith("| None"):
            params[key] = None
        elif kind in _NUMERIC and isinstance(value, str):
            raise ValueError(f"gate spec {text!r}: gate {name!r}, parameter {key!r} must be "
                             f"{_NUMERIC[kind]}, got {value!r}; {name!r} takes {takes}")
    try:
        return _wrapped(cls(**params), wrap)
    except (TypeError, ValueError) as err:
        raise type(err)(f"gate spec {text!r}: {err}") from err


COMBINATOR_PARAMS = ("max_age", "warmup", "budget", "budget_memory", "budget_gain", "budget_trend",
                     "budget_follow", "budget_min_scores", "budget_slack")
"""Spec parameters every gate takes: they wrap it in a combinator (:func:`make_gate`)."""


def _wrapped(gate: ReplanGate, wrap: dict) -> ReplanGate:
    if wrap.get("max_age") is not None:
        gate = MaxAge(gate, wrap["max_age"])
    if wrap.get("warmup") is not None:
        gate = Warmup(gate, wrap["warmup"])
    if wrap.get("budget") is not None:
        options = {k[len("budget_"):]: v for k, v in wrap.items() if k.startswith("budget_")}
        gate = Budget(gate, wrap["budget"], **options)
    return gate


def _spec_text(name: str, params: dict) -> str:
    return name + (":" + ",".join(f"{k}={v}" for k, v in params.items()) if params else "")


def _init_params(cls: type) -> list[inspect.Parameter]:
    """The keyword parameters ``cls(...)`` accepts, following ``**options`` up to the base classes.

    The base class's come first (``beta``, ``lookahead``, then a subclass's options).
    """
    levels: list[list[inspect.Parameter]] = []
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        levels.append([p for p in params if p.name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)])
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    found: dict[str, inspect.Parameter] = {}
    for level in reversed(levels):
        for p in level:
            found.setdefault(p.name, p)
    return list(found.values())


def _accepted_params(cls: type) -> list[str]:
    """Keyword names ``cls(...)`` accepts, following ``**options`` up to the base classes."""
    return [p.name for p in _init_params(cls)]


def _param_types(init: list[inspect.Parameter]) -> dict[str, str]:
    """``{name: annotation text}`` of the parameters ``init`` (``""`` where unannotated)."""
    out = {}
    for p in init:
        ann = p.annotation
        if ann is inspect.Parameter.empty:
            ann = ""
        elif not isinstance(ann, str):
            ann = getattr(ann, "__name__", str(ann))
        out[p.name] = ann
    return out


_PLAIN = (type(None), bool, int, float, str)
_BOUND = {"planner"}


def describe_gate(gate: ReplanGate) -> str:
    """A stable description of a gate's hyper-parameters, e.g. ``"FUT(beta=4.0, lookahead=1, ...)"``.

    It is the class name and every constructor parameter that the gate keeps
    as an attribute of the same name (or with a leading underscore) holding
    ``None``, a bool, a number or a text. Learnt or accumulated state (FSA's
    error sample, counters) and bound objects (the planner) are not part of
    it, so the description of a gate does not change while it runs. The
    trainer stores it in checkpoints and refuses to resume with a gate
    described otherwise.

    Examples:
        >>> describe_gate(make_gate("baseline")) == describe_gate(make_gate("nskip:n=0"))
        True
        >>> describe_gate(make_gate("nskip:n=3"))
        'NSkip(n=3)'
    """
    state = vars(gate)
    parts = []
    for name in _accepted_params(type(gate)):
        if name in _BOUND:
            continue
        for attr in (name, "_" + name):
            if attr in state and isinstance(state[attr], _PLAIN):
                parts.append(f"{name}={state[attr]!r}")
                break
    if isinstance(gate, GateWrapper):
        parts.insert(0, describe_gate(gate.gate))
    return f"{type(gate).__name__}({', '.join(parts)})"


def gate_label(spec: str | tuple[str, dict]) -> str:
    """The row label of a spec, as its gate class's :meth:`~torchrl_aui.gates.ReplanGate.label` gives it.

    The paper's gates use the paper's labels: ``NSKIP3``, ``FSA0.50``,
    ``CB0.50``, ``FUT01β4``, ``BICHO10β64``, ``Baseline``. An unregistered
    name gets the base class's default.

    A combinator's parameters follow the gate's label: ``,max_age=15``,
    ``WARMUP<transitions>-`` before it, and ``@<rate>`` for a budget (the
    gate's threshold is then left out, being only where the budget starts).

    Examples:
        >>> gate_label("fut:beta=4,lookahead=1"), gate_label("nskip:n=0"), gate_label("fsa:c=0.5")
        ('FUT01β4', 'Baseline', 'FSA0.50')
        >>> gate_label("spread:budget=0.2"), gate_label("fsa:c=0.9,max_age=15"), gate_label("nskip:n=24,warmup=1350")
        ('SPREAD@0.2', 'FSA0.90,max_age=15', 'WARMUP1350-NSKIP24')
    """
    name, params = parse_gate_spec(spec) if isinstance(spec, str) else (spec[0].lower(), dict(spec[1]))
    cls = GATES.get(name, ReplanGate)
    wrap = {k: params.pop(k) for k in COMBINATOR_PARAMS if k in params}
    if "budget" in wrap:
        params.pop(cls.threshold_name, None)
    label = cls.label(name, params)
    if wrap.get("max_age") is not None:
        label += f",max_age={wrap['max_age']}"
    if wrap.get("warmup") is not None:
        label = f"WARMUP{wrap['warmup']}-{label}"
    if wrap.get("budget") is not None:
        options = "".join(f",{k[len('budget_'):]}={v}" for k, v in wrap.items() if k.startswith("budget_"))
        label += f"@{wrap['budget']:g}{options}"
    return label
