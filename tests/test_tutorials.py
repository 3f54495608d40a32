"""The tutorials of docs/tutorials/ run as written, and the API pages list every public name.

Each tutorial's ```python blocks are executed in order in one namespace, in a
temporary working directory (the pages write their runs under ``runs/``). A
block whose first line is ``# NAME.py`` is also the module the page tells the
reader to save: it is written there, so that the page's command lines, which
``--import`` it, are parsed and their gate specs built as the command would.
"""
from __future__ import annotations

import importlib
import pkgutil
import re
import shlex
import sys
from pathlib import Path

import pytest
import torch
from conftest import ROOT

import torchrl_aui
from torchrl_aui.cli import build_parser
from torchrl_aui.cli import main as cli_main
from torchrl_aui.gates import GATES, gate_label, make_gate
from torchrl_aui.tasks import get_task
from torchrl_aui.tasks.task import _REGISTRY

TUTORIALS = ROOT / "docs" / "tutorials"
API = ROOT / "docs" / "api"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def blocks(path: Path, language: str = "python") -> list[str]:
    return [body for lang, body in FENCE.findall(path.read_text()) if lang == language]


def commands(path: Path) -> list[list[str]]:
    """The ``torchrl-aui ...`` lines of the page's ```bash blocks, split into words."""
    return [shlex.split(line)[1:] for block in blocks(path, "bash") for line in block.splitlines()
            if line.startswith("torchrl-aui ")]


@pytest.fixture
def tutorial(tmp_path, monkeypatch):
    """Runs a tutorial page in ``tmp_path``; undoes its gate and task registrations and its modules."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    gates, tasks, modules = dict(GATES), dict(_REGISTRY), set(sys.modules)
    threads = torch.get_num_threads()

    def run(name: str) -> dict:
        path = TUTORIALS / name
        code = blocks(path)
        assert code, f"{path} has no python block"
        namespace: dict = {"__name__": "tutorial"}
        for block in code:
            first = block.splitlines()[0]
            if re.fullmatch(r"# \w+\.py", first):
                (tmp_path / first[2:]).write_text(block)
            exec(compile(block, str(path), "exec"), namespace)
        return namespace

    yield run
    GATES.clear()
    GATES.update(gates)
    _REGISTRY.clear()
    _REGISTRY.update(tasks)
    for module in set(sys.modules) - modules:
        if (tmp_path / f"{module}.py").exists():
            del sys.modules[module]
    torch.set_num_threads(threads)


def test_write_your_own_gate(tutorial):
    namespace = tutorial("custom_gate.md")
    assert namespace["calibration"].threshold > 0
    lines = commands(TUTORIALS / "custom_gate.md")
    assert [line[0] for line in lines] == ["train", "calibrate", "exp1", "compare"]
    labels = []
    for words in lines[:3]:
        args = build_parser().parse_args(words)
        GATES.pop("errratio", None)
        sys.modules.pop("mygates", None)
        for module in args.imports:
            importlib.import_module(module)  # what --import does: it registers the gate
        for spec in args.gates:
            if args.command == "calibrate":
                spec += ":ratio=1"  # calibration sets the threshold itself
            labels.append(gate_label(spec))
            assert make_gate(spec).threshold_name in ("n", "ratio")
    assert "ERR2.50" in labels


def test_write_your_own_gate_ends_with_the_comparison_that_decides(tutorial, checkpoint, capsys):
    """The page's last command, run as written but on the toy task's model, with one seed and a short N-Skip curve."""
    tutorial("custom_gate.md")
    words = commands(TUTORIALS / "custom_gate.md")[-1]
    args = build_parser().parse_args(words)
    assert args.imports == ["mygates"] and args.gates == ["errratio"] and args.seeds == list(range(10))
    GATES.pop("errratio", None)
    sys.modules.pop("mygates", None)
    at = words.index("--checkpoint") + 1
    words[at] = checkpoint
    cli_main([*words, "--seeds", "0", "1", "--nskip", "1", "2", "4", "--calibration-episodes", "1",
              "--calibration-iterations", "2", "--workers", "1"])
    table = capsys.readouterr().out
    assert table.count("| errratio |") == 2 and "| baseline |" in table


def test_bring_your_own_task(tutorial):
    namespace = tutorial("custom_task.md")
    assert len(namespace["result"].rows) == 2
    lines = commands(TUTORIALS / "custom_task.md")
    assert lines
    for words in lines:
        args = build_parser().parse_args(words)
        sys.modules.pop("mytasks", None)
        for module in args.imports:
            importlib.import_module(module)
        if args.command == "train":
            get_task(args.task).preset(args.preset)


# ------------------------------------------------------------------ API pages
PACKAGES = sorted({f"torchrl_aui.{m.name}" for m in pkgutil.iter_modules(torchrl_aui.__path__)} - {"torchrl_aui.__main__"}
                  | {"torchrl_aui.training.hooks"})
DIRECTIVE = re.compile(r"^\.\. (auto\w+|currentmodule|py:\w+|module)::\s*(\S+)", re.M)


def documented() -> set[str]:
    """Full names the API pages document: top-level ``auto...`` directives (resolved against ``currentmodule``),
    and every ``__all__`` name of an ``automodule`` with ``:members:``."""
    names = set()
    for page in sorted(API.glob("*.md")):
        module = None
        text = page.read_text()
        for directive, name in DIRECTIVE.findall(text):
            if directive in ("automodule", "currentmodule", "module", "py:module"):
                module = name
                if directive == "automodule" and re.search(
                        rf"^\.\. automodule:: {re.escape(name)}\n(?:   :[\w-]+:.*\n)*   :members:\s*$", text, re.M):
                    names.update(f"{name}.{member}" for member in getattr(importlib.import_module(name), "__all__", ()))
            elif directive.startswith("auto"):
                names.add(name if name.startswith("torchrl_aui.") else f"{module}.{name}")
    return names


def _resolve(name: str):
    module, _, attr = name.rpartition(".")
    try:
        return getattr(importlib.import_module(module), attr)
    except ImportError:
        return _resolve(module).__dict__[attr]


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_has_an_api_entry(package):
    module = importlib.import_module(package)
    if not hasattr(module, "__all__"):
        pytest.skip(f"{package} has no __all__")
    entries = documented()
    objects = [_resolve(name) for name in entries]
    missing = [name for name in module.__all__
               if f"{package}.{name}" not in entries
               and not any(obj is getattr(module, name) for obj in objects
                           if not isinstance(obj, (bool, int, float, str)))]
    assert not missing, f"add {missing} of {package}.__all__ to docs/api/ (an auto... directive)"


def test_every_api_entry_exists():
    for name in sorted(documented()):
        _resolve(name)  # raises for a stale entry


def test_the_site_has_a_page_for_every_api_package():
    pages = " ".join(p.read_text() for p in API.glob("*.md"))
    for package in PACKAGES:
        assert f":: {package}\n" in pages, f"no automodule/currentmodule of {package} in docs/api/"
