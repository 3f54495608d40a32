"""Gates by name, for command lines and experiment sweeps.

A gate spec is ``name`` or ``name:param=value,param=value``, e.g.
``nskip:n=3``, ``fsa:c=0.5``, ``cb:c=0.5``, ``fut:beta=4,lookahead=1``,
``bicho:beta=64,lookahead=10``, ``gap:beta=0.5,lookahead=25``. ``baseline`` is
PETS (``nskip:n=0``).
"""
from __future__ import annotations

import inspect

from .base import ReplanGate
from .bicho import BICHO
from .cb import CB
from .fsa import FSA
from .fut import FUT
from .n_skip import NSkip
from .return_gap import ReturnGap

__all__ = ["GATES", "register_gate", "make_gate", "parse_gate_spec", "gate_label"]

GATES: dict[str, type[ReplanGate]] = {"nskip": NSkip, "fsa": FSA, "cb": CB, "fut": FUT, "bicho": BICHO,
                                    "gap": ReturnGap}


def register_gate(name: str, cls: type[ReplanGate]) -> type[ReplanGate]:
    """Makes ``cls`` available to :func:`make_gate` under ``name``."""
    if not (isinstance(cls, type) and issubclass(cls, ReplanGate)):
        raise TypeError(f"{cls!r} is not a ReplanGate subclass")
    GATES[name.lower()] = cls
    return cls


def _value(text: str):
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
        if not eq:
            raise ValueError(f"gate spec {spec!r}: expected param=value, got {item!r}")
        params[key.strip()] = _value(val.strip())
    return name, params


def make_gate(spec: str | tuple[str, dict], **overrides) -> ReplanGate:
    """Builds a gate from a spec string or ``(name, params)``.

    Raises:
        KeyError: unknown gate name (lists the known ones).
        TypeError: a parameter the gate does not take (lists the ones it takes).
    """
    name, params = parse_gate_spec(spec) if isinstance(spec, str) else (spec[0].lower(), dict(spec[1]))
    if name not in GATES:
        raise KeyError(f"unknown gate {name!r}; known gates: {sorted(GATES) + ['baseline']}")
    cls = GATES[name]
    params.update(overrides)
    accepted = _accepted_params(cls)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise TypeError(f"gate {name!r} takes {accepted}, got unknown {unknown}")
    return cls(**params)


def _accepted_params(cls: type) -> list[str]:
    """Keyword names ``cls(...)`` accepts, following ``**options`` up to the base classes."""
    names: list[str] = []
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        names += [p.name for p in params if p.name != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    return list(dict.fromkeys(names))


def gate_label(spec: str | tuple[str, dict]) -> str:
    """The paper's row label: ``NSKIP3``, ``FSA0.50``, ``CB0.50``, ``FUT01β4``, ``BICHO10β64``, ``Baseline``.

    Examples:
        >>> gate_label("fut:beta=4,lookahead=1"), gate_label("nskip:n=0"), gate_label("fsa:c=0.5")
        ('FUT01β4', 'Baseline', 'FSA0.50')
    """
    name, p = parse_gate_spec(spec) if isinstance(spec, str) else (spec[0].lower(), dict(spec[1]))
    if name == "nskip":
        return "Baseline" if p.get("n", 0) == 0 else f"NSKIP{p['n']}"
    if name in ("fsa", "cb"):
        extra = "".join(f",{k}={v}" for k, v in p.items() if k != "c")
        return f"{name.upper()}{float(p.get('c', 0)):.2f}{extra}"
    if name in ("fut", "bicho", "gap"):
        extra = "".join(f",{k}={v}" for k, v in p.items() if k not in ("beta", "lookahead"))
        return f"{name.upper()}{int(p.get('lookahead', 1)):02d}β{p.get('beta', 0):g}{extra}"
    return name + "".join(f",{k}={v}" for k, v in p.items())
