"""The one way the library reads and writes its files: tensors safely, sweep logs crash-safely.

* :func:`load_file` reads a ``torch.save`` file without running code from it
  (``weights_only=True``). Whatever goes wrong (no file, a truncated or
  corrupt file, a file holding Python objects other than tensors and plain
  data) it raises :class:`LoadError` naming the file; the message never
  suggests loading with ``weights_only=False``.
* :func:`save_file` writes atomically (temp file + ``os.replace``), so a
  crash leaves the previous file intact.
* :func:`read_json` reads one JSON document (a config, a cache) and names
  the file when it is missing or not JSON.
* :func:`read_jsonl` / :func:`append_jsonl` keep a sweep's one-record-per-line
  log: every record is appended as one whole line and flushed to disk, and
  the reader drops (and cuts off) a half-written last line left by a crash
  mid-write, so that resuming the sweep works.
* :func:`provenance` says where a result was made (Python, the CPU and the
  versions of the packages that decide the numbers), to be written beside it.
"""
from __future__ import annotations

import json
import os
import re
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterable

import torch

__all__ = ["LoadError", "load_file", "save_file", "read_json", "read_jsonl", "append_jsonl", "provenance"]

PROVENANCE_PACKAGES = ("torchrl_aui", "torch", "torchrl", "tensordict", "numpy", "mujoco", "gymnasium", "dm_control")


class LoadError(RuntimeError):
    """A file the library reads is missing, unreadable, corrupt or holds unsafe content."""


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_UNSAFE_ADVICE = ("weights_only", "safe_globals", "trust")


def _reason(err: BaseException) -> str:
    """The useful part of torch's error, without its advice on loading unsafely."""
    text = _ANSI.sub("", str(err)).strip()
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].strip()
        found = re.search(r"GLOBAL (\S+) was not an allowed global", text)
        if found:
            return f"it holds a Python object of type {found.group(1)}"
        text = text.split("\n", 1)[0]
    sentences = re.split(r"(?<=\.)\s+", text.replace("\n", " "))
    kept = [s for s in sentences if not any(word in s for word in _UNSAFE_ADVICE)]
    reason = " ".join(kept[:1]).strip()
    return reason or type(err).__name__


def load_file(path: str | os.PathLike, *, what: str = "file", keys: Iterable[str] = (),
              error: type[LoadError] = LoadError) -> Any:
    """Loads a ``torch.save`` file holding tensors and plain data only.

    Args:
        path: the file.
        what: what the file is, for messages (``"checkpoint"``, ``"FSA calibration"``).
        keys: entries the loaded dict must have.
        error: the :class:`LoadError` subclass to raise.

    Raises:
        LoadError: (or ``error``) the file is missing, cannot be read, is
            corrupt or truncated, holds other objects than tensors and plain
            data, or lacks one of ``keys``. The message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"no {what} at {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as err:
        raise error(f"{what} {path} cannot be read: {err.strerror or err}") from err
    except Exception as err:
        raise error(
            f"{what} {path} is corrupt, truncated or holds objects other than tensors and plain data "
            f"({_reason(err)}); nothing in it was run. Recreate it (or delete it if it is a cache)"
        ) from None
    keys = list(keys)
    if keys:
        missing = [k for k in keys if not isinstance(obj, dict) or k not in obj]
        if missing:
            raise error(f"{what} {path} lacks the entries {missing}")
    return obj


def save_file(path: str | os.PathLike, obj: Any) -> Path:
    """``torch.save(obj)`` to ``path`` atomically: a crash while writing leaves the old file intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read_json(path: str | os.PathLike, *, what: str = "file", default: Any = None) -> Any:
    """The JSON document in ``path``; ``default`` when there is no file and a default is given.

    Raises:
        LoadError: the file is missing (and no ``default``), cannot be read,
            or is not JSON; the message names the file.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "config.json"
        >>> read_json(path, default={})
        {}
        >>> _ = path.write_text('{"seed": 0')
        >>> read_json(path, what="config")
        Traceback (most recent call last):
        ...
        torchrl_aui.io.LoadError: config ... is not JSON (Expecting ',' delimiter: line 1 column 11 (char 10))
    """
    path = Path(path)
    if not path.exists():
        if default is not None:
            return default
        raise LoadError(f"no {what} at {path}")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise LoadError(f"{what} {path} cannot be read: {err.strerror or err}") from err
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise LoadError(f"{what} {path} is not JSON ({err})") from None


def read_jsonl(path: str | os.PathLike, *, what: str = "log", repair: bool = True) -> list:
    """The records of a one-JSON-value-per-line log (``[]`` when there is no file).

    A last line without its newline that does not parse is what a crash in
    the middle of :func:`append_jsonl` leaves: it is skipped with a warning
    and, with ``repair``, cut off the file so that the next append starts on
    a fresh line. Blank lines are skipped.

    Raises:
        LoadError: a complete line (one that ends with a newline, or the last
            one when it parses) is not valid JSON; the message names the file
            and the line.
    """
    path = Path(path)
    if not path.exists():
        return []
    try:
        data = path.read_bytes()
    except OSError as err:
        raise LoadError(f"{what} {path} cannot be read: {err.strerror or err}") from err
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line.decode("utf-8")))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise LoadError(f"{what} {path}, line {number}: not a JSON record ({err})") from None
    if tail.strip():
        try:
            records.append(json.loads(tail.decode("utf-8")))
        except (UnicodeDecodeError, json.JSONDecodeError):
            keep = len(data) - len(tail)
            action = "cut off" if repair else "ignored"
            warnings.warn(f"{what} {path}: its last line ({len(tail)} bytes, line {len(lines) + 1}) "
                          f"is incomplete, as a crash while writing leaves it; {action}", stacklevel=2)
            if repair:
                os.truncate(path, keep)
    return records


def append_jsonl(path: str | os.PathLike, record: Any) -> None:
    """Appends ``record`` as one whole JSON line and flushes it to disk.

    If the file does not end with a newline (a last record written without
    one), one is written first, so that records never share a line.
    """
    line = json.dumps(record).encode("utf-8") + b"\n"
    path = Path(path)
    with open(path, "a+b") as f:
        f.seek(0, os.SEEK_END)
        if f.tell():
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                line = b"\n" + line
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def provenance() -> dict[str, Any]:
    """Where a result is made: ``python``, ``platform``, ``cpu`` (its model name), ``torch_threads`` and ``packages``.

    ``packages`` maps each of :data:`PROVENANCE_PACKAGES` to its installed
    version (``None`` if absent). Floating-point results repeat exactly only
    on the same CPU and versions, so every committed result should carry it.

    Examples:
        >>> info = provenance()
        >>> sorted(info) == ["cpu", "packages", "platform", "python", "torch_threads"]
        True
    """
    import platform
    from importlib import metadata

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    packages = {}
    for name in PROVENANCE_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu,
            "torch_threads": torch.get_num_threads(), "packages": packages}
