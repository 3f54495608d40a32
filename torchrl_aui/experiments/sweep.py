"""One resumable sweep runner for every experiment: local processes or a Ray cluster.

A *sweep* runs one picklable top-level function ``fn(job) -> dict`` over a
list of *jobs*. A job is a JSON-serialisable dict (typically one setting and
one seed) and its *key* is its canonical JSON text (:func:`job_key`), or that
of some of its fields. The runner:

* appends each finished job's result to a jsonl log as one line holding the
  result's fields and ``"job_key"`` (:data:`KEY_FIELD`), through
  :func:`torchrl_aui.io.append_jsonl`: one whole line, flushed to disk;
* skips, when rerun on the same log, every job whose key is already there, so
  that a sweep killed mid-run resumes without losing or repeating a finished
  job. A half-written last line left by a kill mid-write is cut off by
  :func:`torchrl_aui.io.read_jsonl`, and its job runs again;
* returns the records (as read back from the log) in job order.

Backends (:data:`BACKENDS`):

* ``"local"``, the default: with ``workers=1`` the jobs run one after the
  other in this process; with ``workers=N`` in a pool of ``N`` processes
  started with ``multiprocessing``'s ``"spawn"`` method.
* ``"ray"``: Ray tasks of one CPU each, at most ``workers`` at a time. With an
  ``address`` the runner joins that existing cluster (``ray.init(address=...)``),
  otherwise it starts a local Ray instance with ``workers`` CPUs; it shuts
  down what it started, and uses (and leaves running) a Ray instance that is
  already initialised. Ray is an optional extra: ``pip install -e ".[ray]"``.
  On a cluster, ``fn``'s module must be importable on every node (install the
  package there, or pass a ``runtime_env`` through ``ray_init``).

The runner adds no randomness and only the driver writes the log: a job's
result depends on the job alone, so that every backend and worker count gives
the same results for the same jobs. ``fn`` must seed itself from the job (and
limit its own threads, e.g. ``torch.set_num_threads(1)``, when jobs run in
parallel). Run one driver per log at a time.

Examples:
    >>> import pathlib, tempfile
    >>> from torchrl_aui.experiments import SweepRunner
    >>> from torchrl_aui.experiments.sweep import example_job
    >>> log = pathlib.Path(tempfile.mkdtemp()) / "sweep.jsonl"
    >>> jobs = [{"setting": s, "seed": seed} for s in ("a", "b") for seed in (0, 1)]
    >>> runner = SweepRunner()  # local, one worker: in this process
    >>> results = runner.run(example_job, jobs, log)
    >>> [(r["setting"], r["seed"]) for r in results]
    [('a', 0), ('a', 1), ('b', 0), ('b', 1)]
    >>> results[0]["job_key"]
    '{"seed":0,"setting":"a"}'
    >>> len(log.read_text().splitlines())
    4
    >>> runner.run(example_job, jobs, log) == results  # all finished: nothing runs again
    True
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import importlib
import json
import multiprocessing
import os
import pickle
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence, Union

from tqdm.auto import tqdm

from ..io import append_jsonl, read_jsonl

__all__ = ["BACKENDS", "KEY_FIELD", "JobError", "SweepRunner", "run_sweep", "job_key", "example_job"]

BACKENDS = ("local", "ray")
"""The names ``backend`` accepts."""

KEY_FIELD = "job_key"
"""The field of a log record that holds its job's key."""

Job = Mapping[str, Any]
JobFn = Callable[[dict], Mapping[str, Any]]
KeySpec = Union[None, Sequence[str], Callable[[dict], str]]
_Outcome = tuple  # (job index, ok, result | exception | (summary, traceback text))

RAY_MISSING = ('the "ray" backend needs Ray, an optional extra of torchrl_aui: '
               'pip install -e ".[ray]" (or pip install "ray==2.60.0")')


_POOL_BROKEN = ("a worker process died while this job or one beside it ran: it was killed (out of memory?), "
                "or the main script lacks the 'if __name__ == \"__main__\":' guard that spawned workers need")


class JobError(RuntimeError):
    """A job of a sweep failed; the message names its key.

    The jobs that finished before (and those that were running alongside) are
    in the log, so rerunning the sweep retries only the failed job and those
    that had not started.
    """


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker process, as text."""

    def __str__(self) -> str:
        return self.args[0]


def job_key(job: Job, key: KeySpec = None) -> str:
    """The stable key of ``job``: the canonical JSON text of the job or of some of its fields.

    Args:
        job: a JSON-serialisable dict.
        key: ``None`` (the whole job), a sequence of field names, or a
            function of the job returning a string.

    Raises:
        TypeError: the job is not a dict, not JSON-serialisable, or ``key``
            returned something else than a string.
        KeyError: the job lacks one of the ``key`` fields.

    Examples:
        >>> job_key({"seed": 3, "gate": "fsa:beta=0.5"})
        '{"gate":"fsa:beta=0.5","seed":3}'
        >>> job_key({"seed": 3, "gate": "fsa", "out": "runs/x"}, key=("gate", "seed"))
        '{"gate":"fsa","seed":3}'
    """
    if not isinstance(job, Mapping):
        raise TypeError(f"a job must be a dict, got {type(job).__name__} {job!r}")
    try:
        text = _canonical(job)
    except (TypeError, ValueError) as err:
        raise TypeError(f"job {job!r} is not JSON-serialisable ({err})") from None
    if key is None:
        return text
    if callable(key):
        value = key(dict(job))
        if not isinstance(value, str):
            raise TypeError(f"key({job!r}) returned {type(value).__name__} {value!r}, not a string")
        return value
    missing = [name for name in key if name not in job]
    if missing:
        raise KeyError(f"job {job!r} lacks the key fields {missing}")
    return _canonical({name: job[name] for name in key})


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _job_keys(jobs: Sequence[Job], key: KeySpec) -> list[str]:
    """The key of every job, checking that no two jobs share one."""
    keys, first = [], {}
    for index, job in enumerate(jobs):
        try:
            k = job_key(job, key)
        except TypeError as err:
            raise TypeError(f"job {index}: {err}") from None
        except KeyError as err:
            raise KeyError(f"job {index}: {err.args[0]}") from None
        if k in first:
            raise ValueError(f"jobs {first[k]} and {index} have the same key {k}; every job must be "
                             f"distinct (add the field that tells them apart, e.g. the seed)")
        first[k] = index
        keys.append(k)
    return keys


def _finished(log: Path, key: KeySpec, schema: Mapping[str, Any] | None = None) -> dict[str, dict]:
    """The records of ``log`` by job key (the first of each key).

    Every record must be a JSON object that meets ``schema`` and holds its
    ``"job_key"``: with ``key`` a list of fields, the canonical JSON of
    exactly those fields. A record without ``"job_key"`` counts as finished
    when it holds all of ``key``'s fields; it is keyed by them, and returned
    with its key added.
    Anything else is a :class:`~torchrl_aui.io.LoadError` naming the line.
    """
    by_fields = key is not None and not callable(key)

    def check(record: dict) -> None:
        value = record.get(KEY_FIELD)
        if value is None:
            if not by_fields or not all(name in record for name in key):
                raise ValueError(f"the record has no {KEY_FIELD!r}" + (f" nor the key fields {list(key)}"
                                                                       if by_fields else ""))
            return
        if not isinstance(value, str):
            raise ValueError(f"{KEY_FIELD!r} must be a string, got {type(value).__name__} {value!r}")
        if by_fields:
            try:
                fields = json.loads(value)
            except json.JSONDecodeError:
                fields = None
            if not isinstance(fields, dict) or sorted(fields) != sorted(key):
                raise ValueError(f"unknown job key {value!r}: this sweep's jobs are keyed by {list(key)}")

    finished = {}
    for record in read_jsonl(log, what="sweep log", schema=schema or {}, check=check):
        if isinstance(record.get(KEY_FIELD), str):
            finished.setdefault(record[KEY_FIELD], record)
        else:
            k = job_key(record, key)
            finished.setdefault(k, {KEY_FIELD: k, **record})
    return finished


def _record(key: str, result: Any) -> dict:
    """The log record of a job's result: its fields and the job key, as JSON reads them back."""
    if not isinstance(result, Mapping):
        raise TypeError(f"job {key} returned {type(result).__name__} {result!r}, not a dict")
    if KEY_FIELD in result and result[KEY_FIELD] != key:
        raise ValueError(f"job {key} returned a {KEY_FIELD!r} field ({result[KEY_FIELD]!r}); "
                         f"the runner writes that field")
    try:
        return json.loads(json.dumps({KEY_FIELD: key, **result}))
    except (TypeError, ValueError) as err:
        raise TypeError(f"job {key} returned a result that is not JSON-serialisable ({err})") from None


def _call(fn: JobFn, job: dict, imports: Sequence[str] = ()) -> tuple[bool, Any]:
    """Runs one job on a worker: ``(True, result)``, or ``(False, (summary, traceback text))``.

    ``imports`` are imported first (a no-op once they are), for what they register.
    """
    try:
        for module in imports:
            importlib.import_module(module)
        return True, fn(job)
    except Exception as err:
        return False, (f"{type(err).__name__}: {err}", traceback.format_exc())


def _schedule(submit: Callable, wait_one: Callable, todo: Iterable[tuple[int, dict]], workers: int,
              stop: list) -> Iterator[_Outcome]:
    """Keeps up to ``workers`` jobs in flight and yields each outcome as it comes.

    ``submit((index, job))`` returns a handle; ``wait_one(handles)`` returns
    ``(handle, (ok, value))`` for one finished handle. Once ``stop`` is
    non-empty no new job starts, and the running ones are still yielded.
    """
    pending, queue = {}, iter(todo)
    while True:
        while not stop and len(pending) < workers:
            item = next(queue, None)
            if item is None:
                break
            pending[submit(item)] = item[0]
        if not pending:
            return
        handle, (ok, value) = wait_one(pending)
        yield pending.pop(handle), ok, value


def _in_process(fn: JobFn, todo: Iterable[tuple[int, dict]], stop: list) -> Iterator[_Outcome]:
    for index, job in todo:
        if stop:
            return
        try:
            yield index, True, fn(job)
        except Exception as err:
            yield index, False, err


def _process_pool(fn: JobFn, todo: list[tuple[int, dict]], workers: int, stop: list,
                  imports: Sequence[str]) -> Iterator[_Outcome]:
    """The jobs on a pool of ``workers`` spawned processes.

    When a worker dies (``kill -9``, out of memory) the pool breaks and
    every job in flight fails with it: the pool is started again and those
    jobs are submitted again, each at most once more. A job in flight at a
    second break is reported failed: the one whose worker dies every time,
    or one that ran beside it both times; a rerun runs whichever is missing.
    A job handed to a pool that broke before any of its jobs reported it
    goes to the new pool without counting a break.
    """
    context = multiprocessing.get_context("spawn")
    size = min(workers, len(todo))
    pool = [cf.ProcessPoolExecutor(max_workers=size, mp_context=context)]
    broken_before: set[int] = set()
    items: dict[cf.Future, tuple[tuple[int, dict], cf.ProcessPoolExecutor, bool]] = {}

    def submit(item):
        try:
            future, ran = pool[0].submit(_call, fn, item[1], imports), True
        except cf.process.BrokenProcessPool as err:  # the pool broke before one of its jobs reported it
            future, ran = cf.Future(), False
            future.set_exception(err)
        items[future] = (item, pool[0], ran)
        return future

    def wait_one(pending):
        while True:
            done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            future = next(iter(done))
            item, owner, ran = items.pop(future)
            try:
                return future, future.result()
            except cf.process.BrokenProcessPool as err:
                if ran and item[0] in broken_before:
                    return future, (False, (_POOL_BROKEN, "".join(traceback.format_exception(err))))
                if ran:
                    broken_before.add(item[0])
                if owner is pool[0]:  # the first of its jobs to report the break: a new pool
                    owner.shutdown(wait=False, cancel_futures=True)
                    pool[0] = cf.ProcessPoolExecutor(max_workers=size, mp_context=context)
                pending[submit(item)] = pending.pop(future)
            except Exception as err:
                return future, (False, err)

    try:
        yield from _schedule(submit, wait_one, todo, workers, stop)
    finally:
        pool[0].shutdown(wait=True, cancel_futures=True)


def _import_ray():
    try:
        import ray
    except ImportError as err:
        raise ImportError(RAY_MISSING) from err
    return ray


def _start_ray(ray, workers: int, address: str | None, init_kwargs: Mapping[str, Any] | None) -> bool:
    """Initialises Ray unless it already is; whether this call started it."""
    if ray.is_initialized():
        return False
    kwargs = dict(init_kwargs or {})
    if address:
        kwargs["address"] = address
    else:
        kwargs.setdefault("num_cpus", workers)
        kwargs.setdefault("include_dashboard", False)
    ray.init(**kwargs)
    return True


def _ray_tasks(fn: JobFn, todo: list[tuple[int, dict]], workers: int, stop: list, address: str | None,
               init_kwargs: Mapping[str, Any] | None, imports: Sequence[str]) -> Iterator[_Outcome]:
    """The jobs as Ray tasks of one CPU each, at most ``workers`` at a time."""
    ray = _import_ray()
    started = _start_ray(ray, workers, address, init_kwargs)

    def wait_one(pending):
        (ref,), _ = ray.wait(list(pending), num_returns=1)
        try:
            return ref, ray.get(ref)
        except Exception as err:  # the task or its worker died
            return ref, (False, err)

    try:
        remote = ray.remote(num_cpus=1)(_call)
        fn_ref = ray.put(fn)
        yield from _schedule(lambda item: remote.remote(fn_ref, item[1], imports), wait_one, todo, workers, stop)
    finally:
        if started:
            ray.shutdown()


def _failure(key: str, value: Any) -> JobError:
    if isinstance(value, BaseException):
        error = JobError(f"job {key} failed: {type(value).__name__}: {value}")
        error.__cause__ = value
    else:
        summary, text = value
        error = JobError(f"job {key} failed: {summary}")
        error.__cause__ = _RemoteTraceback(text)
    return error


@dataclass(frozen=True)
class SweepRunner:
    """Where and how wide a sweep runs: the backend, the number of workers, the cluster.

    Args:
        backend: ``"local"`` (process pool, the default) or ``"ray"``.
        workers: jobs run at once, at least 1. With ``"local"``, 1 runs the
            jobs in this process; with ``"ray"``, the CPUs of the local Ray
            instance it starts, or the tasks it keeps in flight on a cluster.
        address: with ``"ray"``, the address of an existing cluster (as
            ``ray.init(address=...)`` takes it, e.g. ``"auto"`` or
            ``"ray://head:10001"``); ``None`` starts a local instance.
        progress: show a tqdm progress bar.
        ray_init: further keyword arguments of ``ray.init`` (``runtime_env``, ...).
        imports: modules imported in this process and on every worker before
            its jobs, for what they register: a task
            (:func:`~torchrl_aui.tasks.register_task`) or a gate
            (:func:`~torchrl_aui.gates.register_gate`) that the jobs name. On
            a cluster they must be importable on every node.

    Raises:
        ValueError: an unknown backend, ``workers`` not an integer >= 1, or an
            ``address`` without the ``"ray"`` backend.

    Examples:
        >>> SweepRunner(backend="ray", workers=8, address="auto").backend
        'ray'
        >>> SweepRunner(backend="dask")
        Traceback (most recent call last):
        ...
        ValueError: unknown sweep backend 'dask'; known: 'local', 'ray'
    """

    backend: str = "local"
    workers: int = 1
    address: str | None = None
    progress: bool = False
    ray_init: Mapping[str, Any] | None = None
    imports: tuple[str, ...] = ()

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown sweep backend {self.backend!r}; known: "
                             + ", ".join(repr(b) for b in BACKENDS))
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {self.workers!r}")
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"address {self.address!r} is for the 'ray' backend, not {self.backend!r}")
        if self.ray_init is not None and not isinstance(self.ray_init, Mapping):
            raise TypeError(f"ray_init must be a dict of ray.init arguments, got {self.ray_init!r}")
        if isinstance(self.imports, str) or not all(isinstance(m, str) for m in self.imports):
            raise TypeError(f"imports must be a list of module names, got {self.imports!r}")
        object.__setattr__(self, "imports", tuple(self.imports))
        for module in self.imports:  # here too: the driver checks the specs that these modules register
            importlib.import_module(module)

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
        """Adds ``--backend``, ``--workers``, ``--address`` and ``--import`` to a command's parser."""
        parser.add_argument("--backend", choices=BACKENDS, default="local",
                            help="where the jobs run: local processes, or Ray (pip install -e \".[ray]\")")
        parser.add_argument("--workers", type=int, default=1, help="jobs run at once (default 1)")
        parser.add_argument("--address", default=None,
                            help="with --backend ray: an existing cluster's address, e.g. auto; "
                                 "default: a local Ray instance with --workers CPUs")
        parser.add_argument("--import", nargs="+", action="extend", default=[], dest="imports", metavar="MODULE",
                            help="modules to import first, here and on every worker: ones that register "
                                 "your own tasks or gates")
        return parser

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, progress: bool = True) -> "SweepRunner":
        """The runner that the flags of :meth:`add_arguments` describe."""
        return cls(backend=args.backend, workers=args.workers, address=args.address, progress=progress,
                   imports=tuple(getattr(args, "imports", ()) or ()))

    def run(self, fn: JobFn, jobs: Iterable[Job], log: str | os.PathLike, *, key: KeySpec = None,
            on_result: Callable[[dict, dict], Any] | None = None, desc: str = "sweep",
            schema: Mapping[str, Any] | None = None, guard: Callable[[], None] | None = None) -> list[dict]:
        """Runs the jobs that ``log`` does not hold yet and returns every job's record, in job order.

        Args:
            fn: ``fn(job) -> dict``, a top-level function of an importable
                module (the workers receive it pickled by name).
            jobs: JSON-serialisable dicts with distinct keys.
            log: the jsonl file of finished jobs; created with its folder.
            key: what identifies a job in the log; see :func:`job_key`.
            on_result: called as ``on_result(job, record)`` in the driver
                for each job finished by this call, in the order they finish.
            desc: the progress bar's label.
            schema: ``{field: type}`` that every record of the log must
                meet (:func:`~torchrl_aui.io.read_jsonl`).
            guard: called before each record is appended; e.g. a
                :meth:`~torchrl_aui.io.FolderLock.check` that raises when
                another process took the folder.

        Returns:
            One record per job: ``fn``'s result and ``"job_key"``, as read back
            from JSON (tuples become lists).

        Raises:
            TypeError: a job is not a JSON-serialisable dict, ``fn`` cannot
                be sent to spawned workers, or a result is not a
                JSON-serialisable dict.
            ValueError: two jobs have the same key, or a result has a
                ``"job_key"`` field of its own.
            KeyError: a job lacks one of the ``key`` fields.
            JobError: a job raised, or its worker died twice. No new job
                starts then; the ones already running finish and are logged
                first. (A worker that dies once, e.g. killed, has its jobs
                run again on a new one: Ray retries the task, the local pool
                is started again.)
            torchrl_aui.io.LoadError: a record of the log is not a record of
                this sweep (the message names the file and the line).
            ImportError: the ``"ray"`` backend without Ray installed.
        """
        jobs = [dict(job) if isinstance(job, Mapping) else job for job in jobs]
        keys = _job_keys(jobs, key)
        log = Path(log)
        finished = _finished(log, key, schema)
        todo = [(i, job) for i, (job, k) in enumerate(zip(jobs, keys)) if k not in finished]
        if todo:
            self._check_fn(fn)
            log.parent.mkdir(parents=True, exist_ok=True)
        stop: list[JobError | TypeError | ValueError] = []
        with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, disable=not self.progress) as bar, \
                contextlib.closing(self._outcomes(fn, todo, stop)) as outcomes:
            for index, ok, value in outcomes:
                try:
                    if not ok:
                        raise _failure(keys[index], value)
                    record = _record(keys[index], value)
                except (JobError, TypeError, ValueError) as err:
                    stop.append(err)
                    continue
                if guard is not None:
                    guard()
                append_jsonl(log, record)
                finished[keys[index]] = record
                bar.update()
                if on_result is not None:
                    on_result(jobs[index], record)
        if stop:
            raise stop[0]
        return [finished[k] for k in keys]

    def _check_fn(self, fn: JobFn) -> None:
        if not callable(fn):
            raise TypeError(f"fn must be a function of one job, got {fn!r}")
        if self.backend == "local" and self.workers > 1:
            try:
                pickle.dumps(fn)
            except Exception as err:
                raise TypeError(f"fn {fn!r} cannot be sent to spawned worker processes ({err}); make it a "
                                f"top-level function of an importable module") from None

    def _outcomes(self, fn: JobFn, todo: list[tuple[int, dict]], stop: list) -> Iterator[_Outcome]:
        if not todo or (self.backend == "local" and self.workers == 1):
            return _in_process(fn, todo, stop)
        if self.backend == "ray":
            return _ray_tasks(fn, todo, self.workers, stop, self.address, self.ray_init, self.imports)
        return _process_pool(fn, todo, self.workers, stop, self.imports)


def run_sweep(fn: JobFn, jobs: Iterable[Job], log: str | os.PathLike, *, backend: str = "local",
              workers: int = 1, address: str | None = None, key: KeySpec = None, progress: bool = False,
              on_result: Callable[[dict, dict], Any] | None = None, desc: str = "sweep",
              ray_init: Mapping[str, Any] | None = None, imports: Sequence[str] = (),
              schema: Mapping[str, Any] | None = None, guard: Callable[[], None] | None = None) -> list[dict]:
    """``SweepRunner(backend, workers, address, progress, ray_init, imports).run(fn, jobs, log, ...)`` in one call.

    See :class:`SweepRunner` for the arguments and :meth:`SweepRunner.run`
    for what it returns and raises.

    Examples:
        >>> import pathlib, tempfile
        >>> log = pathlib.Path(tempfile.mkdtemp()) / "sweep.jsonl"
        >>> jobs = [{"setting": "a", "seed": seed} for seed in range(3)]
        >>> done = []
        >>> _ = run_sweep(example_job, jobs[:2], log, on_result=lambda job, rec: done.append(job["seed"]))
        >>> _ = run_sweep(example_job, jobs, log, on_result=lambda job, rec: done.append(job["seed"]))
        >>> done  # the second call ran only the new job
        [0, 1, 2]
    """
    runner = SweepRunner(backend=backend, workers=workers, address=address, progress=progress,
                         ray_init=ray_init, imports=tuple(imports))
    return runner.run(fn, jobs, log, key=key, on_result=on_result, desc=desc, schema=schema, guard=guard)


def example_job(job: Mapping[str, Any]) -> dict:
    """A toy job for examples and tests: a normal draw seeded by ``job["seed"]`` alone.

    It shows the contract of a job function: a top-level function, seeded
    from the job only, returning a JSON-serialisable dict.

    Examples:
        >>> example_job({"setting": "a", "seed": 0}) == example_job({"setting": "a", "seed": 0})
        True
    """
    import torch

    generator = torch.Generator().manual_seed(int(job["seed"]))
    value = torch.randn((), generator=generator, dtype=torch.float64).item()
    return {"setting": job.get("setting"), "seed": job["seed"], "value": value}
