"""Replanning gates: when may the agent keep acting upon its imagined plan?

One gate per file; all share :class:`ReplanGate`'s rules and key contract.
See ``docs/gates.md`` for the semantics and how to add a gate.
"""
from .gate import GATE_KEY_NAMES, GateDecision, ReplanGate
from .bicho import BICHO
from .calibrate import pooled_threshold, threshold_for_rate
from .cb import CB
from .combinators import Budget, GateWrapper, MaxAge, Probe, Warmup
from .fsa import FSA
from .fut import FUT
from .n_skip import NSkip
from .projection import KLProjectionGate, ProjectionGate, gaussian_kl
from .return_gap import ReturnGap
from .spread import Spread
from .registry import GATES, gate_label, make_gate, parse_gate_spec, register_gate

__all__ = [
    "GATE_KEY_NAMES",
    "GateDecision",
    "ReplanGate",
    "NSkip",
    "FSA",
    "CB",
    "FUT",
    "BICHO",
    "ReturnGap",
    "Spread",
    "GateWrapper",
    "MaxAge",
    "Warmup",
    "Probe",
    "Budget",
    "ProjectionGate",
    "KLProjectionGate",
    "gaussian_kl",
    "pooled_threshold",
    "threshold_for_rate",
    "GATES",
    "make_gate",
    "parse_gate_spec",
    "gate_label",
    "register_gate",
]
