"""Every module of ``torchrl_aui`` imports only layers below its own (docs/concepts.md, "Layers")."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "torchrl_aui"

# rank of each top-level component; a module may import components of a strictly lower rank
# (and its own component). Siblings of one rank must not import each other.
LAYERS = {
    "keys": 0, "io": 0, "processing": 0, "moved": 0,
    "analysis": 1, "viz": 1,
    "models": 2, "tasks": 2,
    "planners": 3,
    "gates": 4,
    "gated": 5, "factory": 5,
    "training": 6,
    "experiments": 7,
    "cli": 8,
    "__main__": 9,
}


def _component(module: str) -> str:
    return module.split(".")[1]


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The ``torchrl_aui.*`` modules ``path`` imports anywhere (function bodies too), resolved."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("torchrl_aui."))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            elif (node.module or "").startswith("torchrl_aui"):
                target = node.module
            else:
                continue
            if target == "torchrl_aui":  # from torchrl_aui import x / from .. import x: x is the component
                found.update(f"torchrl_aui.{a.name}" for a in node.names)
            else:
                found.add(target)
    return found


MODULES = sorted(p for p in ROOT.rglob("*.py") if p != ROOT / "__init__.py")


def test_every_component_has_a_layer():
    components = {_component(_module_name(p)) for p in MODULES}
    assert components <= set(LAYERS), f"add {sorted(components - set(LAYERS))} to LAYERS (and to docs/concepts.md)"


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down(path):
    mine = _component(_module_name(path))
    upward = sorted(
        target for target in _imports(path)
        if _component(target) != mine and LAYERS[_component(target)] >= LAYERS[mine]
    )
    assert not upward, f"{path.relative_to(ROOT.parent)} ({mine}, layer {LAYERS[mine]}) imports {upward}"


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "torchrl_aui" / "gates"
    pkg.mkdir(parents=True)
    module = pkg / "probe.py"
    module.write_text("from ..planners.cem import x\ndef f():\n    from ..gated import GatedPlanner\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path / "torchrl_aui"
    try:
        assert _imports(module) == {"torchrl_aui.planners.cem", "torchrl_aui.gated"}
    finally:
        ROOT = saved


def _gate_names() -> tuple[set[str], set[str]]:
    from torchrl_aui.gates import GATES

    classes = {cls.__name__ for cls in GATES.values()} | {"ProjectionGate", "KLProjectionGate"}
    return classes, set(GATES) | {"baseline"}


@pytest.mark.parametrize("path", [p for p in MODULES if _component(_module_name(p)) != "gates"],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_no_gate_is_special_cased_outside_the_gates_package(path):
    """No ``isinstance`` of a concrete gate class, no dict keyed by gate names: ask the gate (``ReplanGate``)."""
    classes, names = _gate_names()
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) in ("isinstance", "issubclass"):
            kinds = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
            found += [f"line {node.lineno}: {node.func.id}(..., {k.id})" for k in kinds
                      if isinstance(k, ast.Name) and k.id in classes]
        elif isinstance(node, ast.Dict):
            keys = {k.value for k in node.keys if isinstance(k, ast.Constant) and isinstance(k.value, str)}
            if len(keys & names) >= 2:
                found.append(f"line {node.lineno}: a dict keyed by gate names {sorted(keys & names)}")
    assert not found, f"{path.relative_to(ROOT.parent)}: " + "; ".join(found)


def test_no_two_modules_share_a_file_name():
    names = [p.name for p in MODULES if p.name != "__init__.py"]
    assert sorted({n for n in names if names.count(n) > 1}) == []


def test_benchmarks_define_no_gate():
    import torchrl_aui.gates as G

    bases = {n for n in G.__all__ if isinstance(getattr(G, n), type) and issubclass(getattr(G, n), G.ReplanGate)}
    assert {"ReplanGate", "GateWrapper", "Spread"} <= bases
    found = [f"{path.name}:{node.name}" for path in sorted((ROOT.parent / "benchmarks").glob("*.py"))
             for node in ast.walk(ast.parse(path.read_text()))
             if isinstance(node, ast.ClassDef) and {ast.unparse(b).rpartition(".")[2] for b in node.bases} & bases]
    assert found == [], "gates belong in torchrl_aui/gates"
