"""The public API a TorchRL user holds in their head: short package ``__all__`` lists, each name importable.

The helpers the packages do not export stay importable from their
submodules; the names the packages exported before their ``__all__`` was cut
still resolve there, with a DeprecationWarning naming the submodule.
"""
from __future__ import annotations

import ast
import importlib
import pkgutil
import re
import warnings
from pathlib import Path

import pytest

PACKAGES = ["torchrl_aui", "torchrl_aui.experiments", "torchrl_aui.gates"]
ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted(path for folder in ("torchrl_aui", "tests", "benchmarks", "examples")
                 for path in (ROOT / folder).rglob("*.py") if path != Path(__file__).resolve())


@pytest.mark.parametrize("package", PACKAGES)
def test_every_name_of_all_imports(package):
    module = importlib.import_module(package)
    assert len(module.__all__) == len(set(module.__all__)), "a name is listed twice"
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # a public name is not served by the moved-names shim
        for name in module.__all__:
            namespace: dict = {}
            exec(f"from {package} import {name}", namespace)
            assert namespace[name] is getattr(module, name)
        namespace = {}
        exec(f"from {package} import *", namespace)
        assert set(module.__all__) <= set(namespace)


def test_the_top_level_exports_the_factories_and_train():
    from torchrl_aui import make_gate, make_model, make_planner, train
    from torchrl_aui.factory import make_model as factory_model, make_planner as factory_planner
    from torchrl_aui.gates import make_gate as registry_make_gate
    from torchrl_aui.training import train as online_train

    assert (make_model, make_planner, make_gate, train) == (factory_model, factory_planner, registry_make_gate,
                                                             online_train)


def test_experiments_all_holds_what_a_user_calls():
    import torchrl_aui.experiments as E

    assert len(E.__all__) <= 25
    internal = [name for name in E.__all__
                if name.startswith("check_") or re.search(r"_(SCHEMA|KEY|COLUMNS|FIELDS)$", name)
                or name in ("KEY_FIELD", "CHECK_SEED0")]
    assert internal == []
    for name in ("run_exp1", "run_exp2", "exp2_report", "calibrate_threshold", "calibrate_gates", "SweepRunner"):
        assert name in E.__all__


def test_gates_all_holds_the_gates_combinators_and_registry():
    import torchrl_aui.gates as G

    assert {"ReplanGate", "GateWrapper", "MaxAge", "Warmup", "Probe", "Budget",
            "GATES", "make_gate", "parse_gate_spec", "gate_label", "register_gate"} <= set(G.__all__)
    assert {cls.__name__ for cls in G.GATES.values()} <= set(G.__all__)
    assert not {"gaussian_kl", "pooled_threshold", "threshold_for_rate", "GATE_KEY_NAMES"} & set(G.__all__)


@pytest.mark.parametrize("package, name, submodule", [
    ("torchrl_aui.experiments", "parse_overrides", "options"),
    ("torchrl_aui.experiments", "EPISODE_SCHEMA", "exp1"),
    ("torchrl_aui.experiments", "pretrained_gate", "pretrained"),
    ("torchrl_aui.gates", "threshold_for_rate", "calibrate"),
    ("torchrl_aui.gates", "gaussian_kl", "projection"),
])
def test_a_moved_name_resolves_with_a_warning_naming_its_submodule(package, name, submodule):
    module = importlib.import_module(package)
    assert name not in module.__all__
    with pytest.warns(DeprecationWarning, match=rf"import it from {re.escape(package)}\.{submodule}"):
        found = getattr(module, name)
    assert found is getattr(importlib.import_module(f"{package}.{submodule}"), name)
    with pytest.raises(AttributeError):
        getattr(module, "no_such_name")


def _package_imports(path):
    """``(line, package, name)`` of every ``from <package> import name`` of ``path`` (relative ones resolved)."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield from ((node.lineno, target, a.name) for a in node.names)
    for i, line in enumerate(path.read_text().splitlines(), 1):  # the examples in docstrings too
        m = re.match(r"\s*(?:>>>\s*)?from (torchrl_aui\.\w+) import ([\w, ]+)$", line)
        if m:
            yield from ((i, m.group(1), name.strip()) for name in m.group(2).split(","))


@pytest.mark.parametrize("package", ["torchrl_aui.experiments", "torchrl_aui.gates"])
def test_the_code_imports_only_public_names_from_the_packages(package):
    """A helper is imported from its submodule (``torchrl_aui.experiments.options``), not from the package."""
    module = importlib.import_module(package)
    allowed = set(module.__all__) | {m.name for m in pkgutil.iter_modules(module.__path__)} | {"*"}
    found = [f"{path.relative_to(ROOT)}:{line}: {name}" for path in SOURCES
             for line, target, name in _package_imports(path) if target == package and name not in allowed]
    assert found == [], f"import these from their submodules of {package}: {found}"
