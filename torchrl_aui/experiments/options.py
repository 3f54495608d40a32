"""What every experiment's command line and jobs share: seeds, gate specs, planner and preset overrides."""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Iterable, Mapping, Sequence

from ..gates import gate_label, make_gate
from ..gates.registry import parse_value
from ..io import read_jsonl
from ..tasks.task import PLANNER_FIELDS, PLANNERS, Preset

__all__ = ["PLANNER_FIELDS", "PRESET_FIELDS", "check_planner", "parse_planner", "parse_refresh", "parse_overrides",
           "check_log_planner", "check_seeds", "check_rates", "check_positive_int", "check_gate_list",
           "check_gate_specs", "device_field"]

PRESET_FIELDS = tuple(f.name for f in dataclasses.fields(Preset))
"""Every field of :class:`~torchrl_aui.tasks.Preset`: what training's ``--set`` (and ``overrides``) may change."""


def _value(text: str):
    return None if text.lower() == "none" else parse_value(text)


def parse_overrides(items: str | Iterable[str] | None, accepted: Sequence[str] | None = None, *,
                    what: str = "--set") -> dict:
    """``["population=50", "alpha=0.2"]`` -> ``{"population": 50, "alpha": 0.2}``: the ``--set`` flags of a command.

    Settings are ``key=value`` texts, one per item or comma-separated in one
    (``population=50,alpha=0.2``). A value is read as an integer, then a
    float, then ``true``/``false``/``none``, else kept as text; a
    comma-separated part without ``=`` continues the value before it, which
    becomes a tuple (``weight_decays=0,0,0``).

    Args:
        items: the texts (``None`` or empty: no overrides).
        accepted: the field names allowed; ``None`` allows any.
        what: how the error messages name the flag.

    Raises:
        ValueError: a setting that is not ``key=value``, a key given twice,
            or one not in ``accepted``.

    Examples:
        >>> parse_overrides(["population=50", "alpha=0.2,weight_decays=0,0.5"])
        {'population': 50, 'alpha': 0.2, 'weight_decays': (0, 0.5)}
        >>> parse_overrides(["hidden=3"], accepted=("population", "particles"))
        Traceback (most recent call last):
        ...
        ValueError: --set: unknown field 'hidden'; accepted: population, particles
    """
    values: dict[str, list] = {}
    key = None
    for part in (p.strip() for text in ([items] if isinstance(items, str) else items or ()) for p in text.split(",")):
        if not part:
            continue
        name, eq, text = (t.strip() for t in part.partition("="))
        if not eq:
            if key is None:
                raise ValueError(f"{what}: expected key=value, got {part!r}")
            values[key].append(_value(part))
            continue
        if not name or not text:
            raise ValueError(f"{what}: expected key=value, got {part!r}")
        if name in values:
            raise ValueError(f"{what}: {name!r} is given twice")
        if accepted is not None and name not in accepted:
            raise ValueError(f"{what}: unknown field {name!r}; accepted: {', '.join(accepted)}")
        key, values[name] = name, [_value(text)]
    return {k: v[0] if len(v) == 1 else tuple(v) for k, v in values.items()}


def check_planner(planner: Mapping[str, Any] | None) -> dict:
    """``planner`` as a dict of planner-size overrides, its fields checked against :data:`PLANNER_FIELDS`.

    Raises:
        ValueError: a field that is not a planner field, ``planner`` not a
            planner's name (:data:`~torchrl_aui.tasks.task.PLANNERS`),
            ``execute_best`` not a boolean, or another value that is not a
            number.

    Examples:
        >>> check_planner({"population": 400, "alpha": 0.1})
        {'population': 400, 'alpha': 0.1}
        >>> check_planner({"planner": "icem", "decay": 1.25, "execute_best": True})
        {'planner': 'icem', 'decay': 1.25, 'execute_best': True}
        >>> check_planner({"hidden": 3})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown planner field(s) ['hidden']; known: plan_horizon, population, elites, ...
    """
    planner = dict(planner or {})
    unknown = sorted(set(planner) - set(PLANNER_FIELDS))
    if unknown:
        raise ValueError(f"unknown planner field(s) {unknown}; known: {', '.join(PLANNER_FIELDS)}")
    for key, value in planner.items():
        if key == "planner":
            if value not in PLANNERS:
                raise ValueError(f"planner field 'planner' must be one of {list(PLANNERS)}, got {value!r}")
        elif key == "execute_best":
            if not isinstance(value, bool):
                raise ValueError(f"planner field 'execute_best' must be true or false, got {value!r}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"planner field {key!r} must be a number, got {value!r}")
    return planner


def parse_planner(settings: str | Sequence[str] | None) -> dict:
    """Planner-size overrides from ``key=value`` texts (:func:`parse_overrides`, then :func:`check_planner`).

    Examples:
        >>> parse_planner("population=200,elites=20") == parse_planner(["population=200", "elites=20"])
        True
        >>> parse_planner(None)
        {}
    """
    return check_planner(parse_overrides(settings, what="planner"))


def parse_refresh(items: Sequence[str] | None) -> dict | None:
    """``--refresh SPEC KEY=VALUE...`` as a ``refresh`` setting: ``{"gate": SPEC, **planner fields}``; ``None`` if empty.

    Examples:
        >>> parse_refresh(["nskip:n=0", "population=16", "iterations=1"])
        {'gate': 'nskip:n=0', 'population': 16, 'iterations': 1}
    """
    if not items:
        return None
    return {"gate": items[0], **parse_overrides(items[1:], PLANNER_FIELDS, what="--refresh")}


def _canonical(planner: Mapping) -> str:
    return json.dumps(dict(planner), sort_keys=True)


def check_log_planner(log: str | os.PathLike, planner: Mapping[str, Any]) -> None:
    """Refuses a sweep log whose records were made with other planner overrides (a folder holds one planner's)."""
    records = read_jsonl(log, what="sweep log")
    planner = dict(planner)
    other = {_canonical(r.get("planner") or {}) for r in records if isinstance(r, dict)} - {_canonical(planner)}
    if other:
        raise ValueError(f"{log} holds records of another planner config ({', '.join(sorted(other))}) than "
                         f"{_canonical(planner)}; use another out folder")


def check_rates(rates: Iterable[float], what: str = "targets") -> list[float]:
    """``rates`` as a list of floats: at least one, each a replanning rate in ``(0, 1]``.

    Examples:
        >>> check_rates([0.2, 1])
        [0.2, 1.0]
        >>> check_rates([0.0])
        Traceback (most recent call last):
        ...
        ValueError: targets: a rate must be a number in (0, 1], got 0.0
    """
    if isinstance(rates, (str, int, float)) or not rates:
        raise TypeError(f"{what} must be a non-empty list of rates, got {rates!r}")
    rates = list(rates)
    for rate in rates:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0.0 < rate <= 1.0:
            raise ValueError(f"{what}: a rate must be a number in (0, 1], got {rate!r}")
    return [float(rate) for rate in rates]


def check_positive_int(name: str, value) -> int:
    """``value``, or a ValueError naming ``name`` unless it is an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def check_seeds(seeds: Iterable[int]) -> list[int]:
    """``seeds`` as a list: at least one, distinct integers. A number (a count of seeds) is refused.

    Examples:
        >>> check_seeds(range(3))
        [0, 1, 2]
        >>> check_seeds(3)
        Traceback (most recent call last):
        ...
        TypeError: seeds must be a non-empty list of integers, e.g. [0, 1, 2], got 3 (a list of seeds, not a count)
    """
    listed = [] if isinstance(seeds, (int, str)) else list(seeds)
    if not listed:
        hint = " (a list of seeds, not a count)" if isinstance(seeds, int) else ""
        raise TypeError(f"seeds must be a non-empty list of integers, e.g. [0, 1, 2], got {seeds!r}{hint}")
    if any(isinstance(s, bool) or not isinstance(s, int) for s in listed) or len(set(listed)) != len(listed):
        raise ValueError(f"seeds must be distinct integers, got {listed!r}")
    return listed


def check_gate_list(gates: Sequence[str]) -> list[str]:
    """``gates`` as a list, or a TypeError unless it is a non-empty list of spec texts."""
    if isinstance(gates, str) or not gates or not all(isinstance(g, str) for g in gates):
        raise TypeError(f"gates must be a non-empty list of gate specs, got {gates!r}")
    return list(gates)


def check_gate_specs(gates: Sequence[str]) -> dict[str, str]:
    """``{label: spec}`` of gate specs that each build (:func:`~torchrl_aui.gates.make_gate`), no two of one label.

    The label names a table row and a run folder, so two specs of one label
    (the same spec twice, or ``baseline`` and ``nskip:n=0``) are refused.

    Examples:
        >>> check_gate_specs(["baseline", "nskip:n=3"])
        {'Baseline': 'baseline', 'NSKIP3': 'nskip:n=3'}
    """
    methods: dict[str, str] = {}
    for spec in check_gate_list(gates):
        make_gate(spec)
        label = gate_label(spec)
        if label in methods:
            twice = f"{[spec]} are given twice: " if methods[label] == spec else ""
            raise ValueError(f"gate spec(s) {twice}{methods[label]!r} and {spec!r} have the same label {label!r} "
                             f"(one table row, one run folder); give each gate once")
        methods[label] = spec
    return methods


def device_field(device) -> dict[str, str]:
    """The jobs' ``"device"`` field: ``{}`` on the CPU (so CPU jobs stay as they were logged), else ``{"device": ...}``.

    Examples:
        >>> device_field("cpu"), device_field("cuda")
        ({}, {'device': 'cuda'})
    """
    return {} if str(device) == "cpu" else {"device": str(device)}
