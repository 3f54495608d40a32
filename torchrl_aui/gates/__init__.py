"""Replanning gates: when may the agent keep acting upon its imagined plan?

One gate per file; all share :class:`ReplanGate`'s rules and key contract.
See ``docs/gates.md`` for the semantics and how to add a gate.

The package exports the gates, their base classes, the combinators and the
registry (its ``__all__``). The helpers are imported from their submodules:
the threshold rules :func:`~torchrl_aui.gates.calibrate.threshold_for_rate`
and :func:`~torchrl_aui.gates.calibrate.pooled_threshold`, the divergence
:func:`~torchrl_aui.gates.projection.gaussian_kl` and the key names
:data:`~torchrl_aui.gates.gate.GATE_KEY_NAMES`.
"""

from ..moved import moved_names
from .gate import GateDecision, ReplanGate
from .bicho import BICHO
from .cb import CB
from .combinators import Budget, GateWrapper, MaxAge, Probe, Warmup
from .fsa import FSA
from .fut import FUT
from .n_skip import NSkip
from .projection import KLProjectionGate, ProjectionGate
from .return_gap import ReturnGap
from .spread import Spread
from .registry import GATES, gate_label, make_gate, parse_gate_spec, register_gate

__all__ = [
    # the interface a gate implements
    "ReplanGate",
    "GateDecision",
    "ProjectionGate",
    "KLProjectionGate",
    # the gates
    "NSkip",
    "FSA",
    "CB",
    "FUT",
    "BICHO",
    "ReturnGap",
    "Spread",
    # combinators
    "GateWrapper",
    "MaxAge",
    "Warmup",
    "Probe",
    "Budget",
    # the registry
    "GATES",
    "make_gate",
    "parse_gate_spec",
    "gate_label",
    "register_gate",
]

# Names this package exported before its __all__ was cut to the gates and their registry: still found here,
# with a DeprecationWarning naming the submodule to import them from.
_MOVED = {"gate": ("GATE_KEY_NAMES",), "calibrate": ("pooled_threshold", "threshold_for_rate"),
          "projection": ("gaussian_kl",)}
__getattr__ = moved_names(__name__, _MOVED)
