"""Every module of ``torchrl_aui`` imports only layers below its own (docs/concepts.md, "Layers")."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "torchrl_aui"

# rank of each top-level component; a module may import components of a strictly lower rank
# (and its own component). Siblings of one rank must not import each other.
LAYERS = {
    "keys": 0, "io": 0, "processing": 0,
    "analysis": 1, "plotting": 1,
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
