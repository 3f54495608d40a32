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
* :func:`append_csv` adds rows to a results table that several runs of a
  benchmark fill, and refuses one whose header has other columns.
* :class:`FolderLock` keeps a second process out of a folder that one is
  writing (an advisory ``fcntl`` lock on ``<folder>/.torchrl_aui.lock``).
* :func:`provenance` says where a result was made (Python, the CPU and the
  versions of the packages that decide the numbers), to be written beside it.
"""
from __future__ import annotations

import csv
import json
import os
import re
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch

__all__ = ["LoadError", "FolderLockedError", "FolderLock", "load_file", "save_file", "read_json", "read_jsonl",
           "append_jsonl", "append_csv", "provenance", "NUMBER"]

NUMBER = (int, float)
"""A schema type of :func:`read_jsonl`: an integer or a float (not a bool)."""

PROVENANCE_PACKAGES = ("torchrl_aui", "torch", "torchrl", "tensordict", "numpy", "mujoco", "gymnasium", "dm_control")


class LoadError(RuntimeError):
    """A file the library reads is missing, unreadable, corrupt or holds unsafe content."""


class FolderLockedError(RuntimeError):
    """Another live process holds the folder's lock; the message names the folder and the holder."""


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


def read_jsonl(path: str | os.PathLike, *, what: str = "log", repair: bool = True,
               schema: Mapping[str, type | tuple] | None = None, check: Callable[[dict], None] | None = None) -> list:
    """The records of a one-JSON-value-per-line log (``[]`` when there is no file).

    A last line without its newline that does not parse is what a crash in
    the middle of :func:`append_jsonl` leaves: it is skipped with a warning
    and, with ``repair``, cut off the file so that the next append starts on
    a fresh line. Blank lines are skipped.

    With ``schema`` (``{field: type or tuple of types}``, :data:`NUMBER` for
    a number) every record must be a JSON object holding those fields with
    those types (``None`` allowed where the types include ``type(None)``);
    ``check(record)`` may raise ``ValueError`` for what a schema cannot say.

    Raises:
        LoadError: a complete line (one that ends with a newline, or the last
            one when it parses) is not valid JSON, or a record breaks the
            schema or ``check``; the message names the file and the line.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "episodes.jsonl"
        >>> _ = path.write_text('{"seed": 0, "reward": 1.5}\\n[1, 2, 3]\\n')
        >>> read_jsonl(path, what="episode log", schema={"seed": int, "reward": NUMBER})
        Traceback (most recent call last):
        ...
        torchrl_aui.io.LoadError: episode log ..., line 2: a record is a JSON object, got list [1, 2, 3]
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
            record = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise LoadError(f"{what} {path}, line {number}: not a JSON record ({err})") from None
        records.append(_checked(record, schema, check, f"{what} {path}, line {number}"))
    if tail.strip():
        try:
            record = json.loads(tail.decode("utf-8"))
            records.append(_checked(record, schema, check, f"{what} {path}, line {len(lines) + 1}"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            keep = len(data) - len(tail)
            action = "cut off" if repair else "ignored"
            warnings.warn(f"{what} {path}: its last line ({len(tail)} bytes, line {len(lines) + 1}) "
                          f"is incomplete, as a crash while writing leaves it; {action}", stacklevel=2)
            if repair:
                os.truncate(path, keep)
    return records


def _checked(record: Any, schema: Mapping[str, type | tuple] | None, check: Callable[[dict], None] | None,
             where: str) -> Any:
    """``record``, or a :class:`LoadError` at ``where`` if it breaks ``schema`` or ``check``."""
    if schema is None and check is None:
        return record
    if not isinstance(record, dict):
        text = json.dumps(record)
        raise LoadError(f"{where}: a record is a JSON object, got {type(record).__name__} "
                        f"{text[:60] + '...' if len(text) > 60 else text}")
    for field, types in (schema or {}).items():
        if field not in record:
            raise LoadError(f"{where}: the record lacks its field {field!r} (it has {sorted(record)})")
        value, types = record[field], types if isinstance(types, tuple) else (types,)
        if (isinstance(value, bool) and bool not in types) or not isinstance(value, types):
            names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise LoadError(f"{where}: field {field!r} must be {names}, got {type(value).__name__} {value!r}")
    if check is not None:
        try:
            check(record)
        except ValueError as err:
            raise LoadError(f"{where}: {err}") from None
    return record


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


def append_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]], fields: Iterable[str]) -> Path:
    """Appends ``rows`` to the CSV table ``path`` with columns ``fields``, the header first if the file is new.

    Creates the parent folder. A key of a row outside ``fields`` is an error,
    as is an existing file whose header is not ``fields``: appending would
    shift its columns.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "t" / "table.csv"
        >>> _ = append_csv(path, [{"a": 1, "b": 2}], ["a", "b"])
        >>> _ = append_csv(path, [{"a": 3}], ["a", "b"])
        >>> path.read_text().splitlines()
        ['a,b', '1,2', '3,']
        >>> append_csv(path, [{"a": 4}], ["a", "c"])
        Traceback (most recent call last):
        ...
        ValueError: ... has the columns ['a', 'b'], not ['a', 'c']; write to another file
    """
    path, fields = Path(path), list(fields)
    if path.exists() and path.stat().st_size:
        with open(path, newline="") as f:
            header = next(csv.reader(f), [])
        if header != fields:
            raise ValueError(f"{path} has the columns {header}, not {fields}; write to another file")
        new = False
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        new = True
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerows(rows)
    return path


def provenance() -> dict[str, Any]:
    """Where a result is made: ``python``, ``platform``, ``cpu``, ``cpu_id``, ``cpu_capability``, ``torch_threads``
    and ``packages``.

    ``cpu`` is the model name, ``cpu_id`` the family, model and stepping
    (``/proc/cpuinfo``; a virtual machine may name every AMD EPYC alike,
    while family 25 model 1 is Zen 3 and model 17 Zen 4), and
    ``cpu_capability`` the vector instructions torch's CPU kernels use
    (``"AVX2"``, ``"AVX512"``, ...). ``packages`` maps each of
    :data:`PROVENANCE_PACKAGES` to its installed version (``None`` if
    absent). Floating-point results repeat exactly only on the same CPU and
    versions (one command gave other episodes on a Zen 3 than on a Zen 4
    CPU), so every committed result should carry it.

    Examples:
        >>> info = provenance()
        >>> sorted(info) == ["cpu", "cpu_capability", "cpu_id", "packages", "platform", "python", "torch_threads"]
        True
    """
    import platform
    from importlib import metadata

    cpu = platform.processor() or platform.machine()
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor's block
                name, _, value = line.partition(":")
                fields[name.strip()] = value.strip()
    except OSError:
        pass
    cpu = fields.get("model name", cpu)
    cpu_id = (" ".join(f"{k} {fields[n]}" for k, n in (("family", "cpu family"), ("model", "model"),
                                                         ("stepping", "stepping")) if n in fields) or None)
    packages = {}
    for name in PROVENANCE_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu, "cpu_id": cpu_id,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch_threads": torch.get_num_threads(),
            "packages": packages}


LOCK_NAME = ".torchrl_aui.lock"
"""The lock file of a folder that a command writes (:class:`FolderLock`)."""


class FolderLock:
    """Holds a folder for one process: a second process that asks for it is refused at once.

    ``acquire()`` (or ``with FolderLock(folder, "train"):``) creates the
    folder, takes an exclusive, non-blocking ``fcntl.flock`` on
    ``<folder>/.torchrl_aui.lock`` and writes the holder into it: pid, host,
    command, start time and a unique ``run_id``. The kernel releases the lock
    when its process dies, however it dies, so a lock left by a dead process
    is simply taken over, with a warning naming the holder it replaces.

    On a shared filesystem ``flock`` may not hold (NFS emulates it with POSIX
    locks only where the server supports them). :meth:`check`, which the
    commands call before each write of their records, is the second guard:
    it raises if the lock file no longer names this holder's ``run_id``, the
    trace a second process leaves when its lock was wrongly granted. And a
    lock file naming a live process of this host other than this one is
    refused even when ``flock`` grants the lock.

    Args:
        folder: the folder to hold.
        command: what holds it, for the messages (``"train"``, ``"exp1"``).

    Raises:
        FolderLockedError: (``acquire``, ``check``) another live process holds the folder.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with FolderLock(folder, "train"):
        ...     FolderLock(folder, "exp1").acquire()  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_aui.io.FolderLockedError: ... is in use by train (pid ..., host ...); ...
    """

    def __init__(self, folder: str | os.PathLike, command: str):
        self.folder, self.command = Path(folder), command
        self.path = self.folder / LOCK_NAME
        self.run_id: str | None = None
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        import fcntl
        import socket
        import time
        import uuid

        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise FolderLockedError(self._refusal(holder)) from None
        old = _holder(fd)
        if old and old.get("host") == socket.gethostname() and old.get("pid") != os.getpid() \
                and _alive(old.get("pid")):
            os.close(fd)
            raise FolderLockedError(self._refusal(old) + " (its lock file names a live process although the "
                                    "lock was granted: this filesystem may not support locks)")
        if old:
            warnings.warn(f"{self.folder}: took over the lock of {old.get('command')} (pid {old.get('pid')}, "
                          f"host {old.get('host')}, since {old.get('started')}), which is no longer running",
                          stacklevel=2)
        self.run_id = uuid.uuid4().hex
        holder = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                  "started": time.strftime("%Y-%m-%d %H:%M:%S"), "run_id": self.run_id}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def check(self) -> None:
        """Raises :class:`FolderLockedError` unless the lock file still names this holder."""
        if self._fd is None:
            return
        try:
            holder = json.loads(self.path.read_text() or "{}")
        except (OSError, json.JSONDecodeError):
            holder = {}
        if holder.get("run_id") != self.run_id:
            raise FolderLockedError(f"{self.folder} was taken by another process while this {self.command} "
                                    f"wrote it: {self._who(holder)}; stop one of them (the filesystem does "
                                    f"not keep its locks)")

    def release(self) -> None:
        """Empties the lock file and releases the lock (the file stays, so that no other process loses its lock)."""
        import fcntl

        if self._fd is None:
            return
        try:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def _refusal(self, holder: dict) -> str:
        return (f"{self.folder} is in use by {self._who(holder)}; wait for it to finish, stop it, or write to "
                f"another folder")

    @staticmethod
    def _who(holder: dict) -> str:
        if not holder:
            return "another process"
        return (f"{holder.get('command')} (pid {holder.get('pid')}, host {holder.get('host')}, "
                f"since {holder.get('started')})")


def _holder(fd: int) -> dict:
    """The holder a lock file records (``{}`` if it records none)."""
    try:
        text = os.pread(fd, 4096, 0).decode()
        holder = json.loads(text) if text.strip() else {}
        return holder if isinstance(holder, dict) else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}


def _alive(pid) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
