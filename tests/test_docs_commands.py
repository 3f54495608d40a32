"""Every command line quoted in README.md, docs/*.md, docs/results/*.md and docs/tutorials/*.md parses.

What is checked: the lines of fenced code blocks and the inline code spans
that start with ``torchrl-aui ``, ``python -m torchrl_aui ``,
``python examples/`` or ``python benchmarks/``. A trailing ``\\`` joins a
line with the next one; ``# ...`` comments are dropped; ``$NAME`` takes the
value of a ``NAME=...`` line earlier in the same code block (split into
words, as an unquoted shell expansion). Each command is parsed by
``torchrl_aui.cli.build_parser()`` (``torchrl-aui``), by
``torchrl_aui.cli.<command>_arguments`` (``examples/<script>.py``, which take
the flags of the matching subcommand) or by the script's ``build_parser()``
(``benchmarks/<script>.py``, and examples without a subcommand such as
``examples/plan_against_reality.py``); its ``--set`` settings must name fields that the
command accepts, and a single ``--seeds N`` must be ``--seeds 0`` (the old
scripts read ``--seeds 10`` as a count of ten seeds; a list parser reads it
as seed 10, so a single seed other than 0 is taken for an unconverted count).
A failure names the file and line of the command.

What is skipped: commands with a placeholder (``...``, ``…``, ``<...>`` or
an upper-case word, e.g. ``--gates <the specs in the table>``,
``torchrl-aui COMMAND --help``), since they are not meant to run as written,
and inline spans that only name a program or subcommand (``torchrl-aui
exp1``, ``python examples/train.py``) without arguments.
``test_the_guard_finds_the_commands`` prints how many commands were checked
and skipped. The example commands in the docstrings of ``benchmarks/*.py``
are checked the same way.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import functools
import io
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import ROOT, load_script

from torchrl_aui import cli
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides

PREFIXES = ("torchrl-aui ", "python -m torchrl_aui ", "python examples/", "python benchmarks/")
PLACEHOLDER = re.compile(r"\.\.\.|…|<[^<>]+>|(?<![$\w/-])[A-Z][A-Z0-9_]+(?![\w-])")
ASSIGNMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)=(.*)$")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE = re.compile(r"(?<!`)`([^`]+)`(?!`)")
EXAMPLES = {"train": "train", "exp1": "exp1", "exp2": "exp2", "calibrate": "calibrate", "exp2_report": "report"}
SET_FIELDS = {"train": cli.PRESET_FIELDS, "exp2": cli.PRESET_FIELDS, "exp1": PLANNER_FIELDS,
              "calibrate": PLANNER_FIELDS}


@dataclass(frozen=True)
class Command:
    path: str
    line: int
    text: str
    variables: tuple[tuple[str, str], ...] = ()
    inline: bool = False

    @property
    def where(self) -> str:
        return f"{self.path}:{self.line}"


def _is_command(text: str) -> bool:
    return text.startswith(PREFIXES)


def extract(markdown: str, path: str = "<text>") -> list[Command]:
    """The command lines quoted in ``markdown``: fenced code lines (``\\`` continuations joined) and inline spans."""
    commands: list[Command] = []
    lines = markdown.splitlines()
    prose: list[tuple[int, str]] = []  # (line number, text) outside fences
    i, fence, variables = 0, None, {}
    while i < len(lines):
        line = lines[i]
        match = FENCE.match(line)
        if match and (fence is None or match.group(1) == fence):
            fence, variables = (match.group(1) if fence is None else None), {}
            i += 1
            continue
        if fence is None:
            prose.append((i + 1, line))
            i += 1
            continue
        start, text = i + 1, line.strip()
        while text.endswith("\\") and i + 1 < len(lines):
            i += 1
            text = text[:-1].rstrip() + " " + lines[i].strip()
        i += 1
        if _is_command(text):
            commands.append(Command(path, start, text, tuple(variables.items())))
            continue
        try:
            words = shlex.split(text, comments=True)
        except ValueError:  # not shell (an unbalanced quote in a Python block)
            words = []
        assigned = ASSIGNMENT.match(words[0]) if len(words) == 1 else None
        if assigned:
            variables[assigned.group(1)] = assigned.group(2)
    text = "\n".join(line for _, line in prose)
    numbers = [n for n, _ in prose]
    for match in INLINE.finditer(text):
        span = " ".join(match.group(1).split())
        if _is_command(span):
            commands.append(Command(path, numbers[text.count("\n", 0, match.start())], span, inline=True))
    return sorted(commands, key=lambda c: c.line)


def argv_of(command: Command) -> tuple[str, list[str]]:
    """``(program, arguments)``: the program is ``torchrl-aui`` or the script's path."""
    try:
        words = shlex.split(command.text, comments=True)
    except ValueError as err:
        raise AssertionError(f"{command.where}: {command.text}: {err}") from err
    variables = dict(command.variables)
    argv: list[str] = []
    for word in words:
        if word.startswith("$"):
            name = word[1:].strip("{}")
            if name not in variables:
                raise AssertionError(f"{command.where}: ${name} is not set earlier in its code block")
            argv += variables[name].split()
        else:
            argv.append(word)
    if argv[0] == "torchrl-aui":
        return "torchrl-aui", argv[1:]
    if argv[:3] == ["python", "-m", "torchrl_aui"]:
        return "torchrl-aui", argv[3:]
    return argv[1], argv[2:]


def skip_reason(command: Command) -> str | None:
    """Why ``command`` is not checked (a placeholder, or a span naming a program), or ``None``."""
    if PLACEHOLDER.search(command.text):
        return "placeholder"
    try:
        words = shlex.split(command.text, comments=True)
    except ValueError:  # an unbalanced quote: check() fails it
        return None
    program = 3 if words[:3] == ["python", "-m", "torchrl_aui"] else 1 if words[0] == "torchrl-aui" else 2
    if command.inline and len(words) <= program + (program != 2):
        return "names a program, no arguments"
    return None


@functools.cache
def _script(folder: str, name: str):
    return load_script(folder, name)


def _parse(parser: argparse.ArgumentParser, argv: list[str], where: str) -> argparse.Namespace:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parser.parse_args(argv)
    except SystemExit as exc:
        message = (err.getvalue().strip().splitlines() or [f"exit status {exc.code}"])[-1]
        raise AssertionError(f"{where}: does not parse: {message}") from exc


def check(command: Command) -> None:
    """Parses ``command`` with the parser that its program uses; AssertionError naming its file and line if not."""
    program, argv = argv_of(command)
    where = f"{command.where}: {command.text}"
    folder, _, script = program.rpartition("/")
    if program == "torchrl-aui":
        args = _parse(cli.build_parser(), argv, where)
        name = args.command
    elif folder == "examples" and script.removesuffix(".py") in EXAMPLES:
        name = EXAMPLES[script.removesuffix(".py")]
        args = _parse(getattr(cli, f"{name}_arguments")(argparse.ArgumentParser(prog=program)), argv, where)
    elif folder in ("benchmarks", "examples") and (ROOT / program).is_file():
        module = _script(folder, script.removesuffix(".py"))
        assert hasattr(module, "build_parser"), f"{where}: {program} has no build_parser()"
        args = _parse(module.build_parser(), argv, where)
        name = None
        if getattr(args, "sets", None):
            try:
                if hasattr(module, "_parse_overrides"):  # tasks.py: TASK:FIELD=VALUE
                    module._parse_overrides(args.sets)
                else:
                    parse_overrides(args.sets, PLANNER_FIELDS)
            except ValueError as err:
                raise AssertionError(f"{where}: {err}") from err
    else:
        raise AssertionError(f"{where}: no such example or benchmark script with a parser")
    seeds = getattr(args, "seeds", None)
    if "--seeds" in argv and isinstance(seeds, list) and len(seeds) == 1 and seeds[0] != 0:
        raise AssertionError(f"{where}: --seeds {seeds[0]} reads as the old seed count; write the seeds as a list")
    if name in SET_FIELDS:
        try:
            parse_overrides(args.sets, SET_FIELDS[name])
        except ValueError as err:
            raise AssertionError(f"{where}: {err}") from err


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs" / "results").glob("*.md")),
        *sorted((ROOT / "docs" / "tutorials").glob("*.md"))]
ALL = [c for doc in DOCS for c in extract(doc.read_text(encoding="utf-8"), str(doc.relative_to(ROOT)))]
CHECKED = [c for c in ALL if skip_reason(c) is None]
SKIPPED = [(c, skip_reason(c)) for c in ALL if skip_reason(c) is not None]
DOCSTRINGS = [c for script in sorted((ROOT / "benchmarks").glob("*.py"))
              for c in extract(f"```\n{ast.get_docstring(ast.parse(script.read_text(encoding='utf-8'))) or ''}\n```",
                               str(script.relative_to(ROOT)))
              if skip_reason(c) is None]


@pytest.mark.parametrize("command", CHECKED, ids=[c.where for c in CHECKED])
def test_quoted_command_parses(command):
    check(command)


@pytest.mark.parametrize("command", DOCSTRINGS, ids=[c.where for c in DOCSTRINGS])
def test_benchmark_docstring_command_parses(command):
    check(command)


def test_the_guard_finds_the_commands():
    print(f"\n{len(CHECKED)} commands checked, {len(SKIPPED)} skipped "
          f"(and {len(DOCSTRINGS)} in benchmark docstrings):")
    for command, reason in SKIPPED:
        print(f"  {command.where} ({reason}): {command.text[:80]}")
    texts = [c.text for c in CHECKED]
    assert "torchrl-aui train --task pets_cartpole --preset cpu --episodes 15 --seeds 0" in texts  # README's main job
    assert any(t.startswith("python benchmarks/gates_vs_nskip.py") and "--fixed" in t for t in texts)
    assert len(CHECKED) >= 30, len(CHECKED)
    assert {c.path for c in CHECKED} >= {"README.md", "docs/results.md", "docs/tasks.md", "docs/speed.md"}


def test_extract_joins_continuations_expands_variables_and_skips_placeholders():
    text = "\n".join([
        "Run `torchrl-aui exp1 --checkpoint a.pt --seeds 0 1` or `torchrl-aui exp1`, not `pip install x`;",
        "a span across lines: `torchrl-aui report",
        "--runs r`.",
        "```bash",
        'P="population=50 elites=5"',
        "torchrl-aui exp1 --checkpoint a.pt \\",
        "    --set $P --gates baseline  # a comment",
        "python benchmarks/planner.py --presets cpu ...",
        "```",
        "    ```",
        "    python examples/train.py --seeds 0 --gates <gate>",
        "    ```",
        "`torchrl-aui COMMAND --help`, `torchrl-aui exp1 --checkpoint $CKPT` `python examples/train.py --logger csv`",
    ])
    commands = extract(text, "x.md")
    assert [(c.line, c.text) for c in commands] == [
        (1, "torchrl-aui exp1 --checkpoint a.pt --seeds 0 1"), (1, "torchrl-aui exp1"),
        (2, "torchrl-aui report --runs r"),
        (6, "torchrl-aui exp1 --checkpoint a.pt --set $P --gates baseline  # a comment"),
        (8, "python benchmarks/planner.py --presets cpu ..."),
        (11, "python examples/train.py --seeds 0 --gates <gate>"), (13, "torchrl-aui COMMAND --help"),
        (13, "torchrl-aui exp1 --checkpoint $CKPT"), (13, "python examples/train.py --logger csv")]
    assert argv_of(commands[3])[1] == ["exp1", "--checkpoint", "a.pt", "--set", "population=50", "elites=5",
                                       "--gates", "baseline"]
    assert [skip_reason(c) for c in commands] == [None, "names a program, no arguments", None, None,
                                                   "placeholder", "placeholder", "placeholder", None, None]
    for c in commands[:4:2] + [commands[3], commands[8]]:
        check(c)
    with pytest.raises(AssertionError, match=r"x.md:13: .*\$CKPT is not set earlier"):
        check(commands[7])
    run_folder = extract("`torchrl-aui exp1 --checkpoint runs/x/SPREAD0.213/seed0/checkpoint.pt`", "y.md")[0]
    assert skip_reason(run_folder) is None  # an upper-case run folder in a path is not a placeholder


@pytest.mark.parametrize("text, message", [
    ("torchrl-aui exp1 --checkpoint a.pt --seeds 10 --planner population=200", "does not parse"),
    ("torchrl-aui exp1 --checkpoint a.pt --set hidden=3", "unknown field 'hidden'"),
    ("torchrl-aui calibrate --checkpoint a.pt --check-seeds 30", "does not parse"),
    ("python examples/exp2.py --methods baseline", "does not parse"),
    ("python benchmarks/gates_vs_nskip.py --checkpoint a.pt --first-seed 10", "does not parse"),
    ("python benchmarks/gate_readings.py --checkpoint a.pt --gates fsa --set population=1,hiden=2", "hiden"),
    ("python benchmarks/tasks.py --override pets_reacher:epochs=3", "does not parse"),
    ("python benchmarks/no_such_script.py --seeds 0", "no such example or benchmark"),
    ('torchrl-aui exp1 --checkpoint "a.pt', "No closing quotation"),
    ("python benchmarks/fut_kl_terms.py --checkpoint a.pt --seeds 3", "old seed count"),
    ("torchrl-aui exp1 --checkpoint a.pt --seeds 10 --out o", "old seed count"),
])
def test_an_old_or_wrong_command_fails_naming_its_line(text, message):
    (command,) = extract(f"intro\n\n```\n{text}\n```\n", "docs/x.md")
    with pytest.raises(AssertionError, match=re.escape(message)) as err:
        check(command)
    assert str(err.value).startswith("docs/x.md:4: ")
