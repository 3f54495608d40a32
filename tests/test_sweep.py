"""The sweep runner: resume after a kill, a half-written log line, worker counts and backends, bad input."""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import signal
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path

import pytest
import sweep_jobs

from torchrl_aui.experiments import JobError, SweepRunner, run_sweep
from torchrl_aui.experiments.sweep import KEY_FIELD, _start_ray, example_job, job_key
from torchrl_aui.io import LoadError, read_jsonl

TESTS = str(Path(__file__).resolve().parent)
KEY = ("setting", "seed")


def make_jobs(calls: Path, settings=("a", "b"), seeds=range(3)) -> list[dict]:
    return [{"setting": s, "seed": seed, "calls": str(calls)} for s in settings for seed in seeds]


def expected(jobs: list[dict]) -> list[dict]:
    """The records of a clean in-process run, without recording calls."""
    return [{KEY_FIELD: job_key(job, KEY), **sweep_jobs.record_call({**job, "calls": os.devnull})} for job in jobs]


def called(calls: Path) -> Counter:
    return Counter((s, seed) for s, seed, _ in sweep_jobs.calls(calls))


def logged(log: Path) -> Counter:
    return Counter(r[KEY_FIELD] for r in read_jsonl(log))


def test_resume_skips_finished_jobs_and_repeats_none(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls)
    first = run_sweep(sweep_jobs.record_call, jobs[:3], log, key=KEY)
    assert first == expected(jobs[:3])
    new = []
    results = run_sweep(sweep_jobs.record_call, jobs, log, key=KEY,
                        on_result=lambda job, record: new.append((job["setting"], job["seed"], record["value"])))
    assert results == expected(jobs)
    assert [(s, seed) for s, seed, _ in new] == [("b", 0), ("b", 1), ("b", 2)]
    assert [value for *_, value in new] == [r["value"] for r in results[3:]]
    assert called(calls) == Counter((j["setting"], j["seed"]) for j in jobs)
    assert set(logged(log).values()) == {1} and len(logged(log)) == len(jobs)
    assert run_sweep(sweep_jobs.record_call, jobs, log, key=KEY) == results
    assert sum(called(calls).values()) == len(jobs)


def test_killed_sweep_resumes_without_loss_or_repeat(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    code = ("import json, sys; sys.path.insert(0, sys.argv[3]); import sweep_jobs; "
            "from torchrl_aui.experiments import run_sweep; "
            "run_sweep(sweep_jobs.kill_on_seed, json.loads(sys.argv[1]), sys.argv[2], key=('setting', 'seed'))")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(jobs), str(log), TESTS],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert sorted(r["seed"] for r in read_jsonl(log)) == [0, 1]
    results = run_sweep(sweep_jobs.record_call, jobs, log, key=KEY)
    assert results == expected(jobs)
    assert called(calls) == Counter({("a", seed): 1 for seed in range(4)})  # the killed job had not recorded
    assert logged(log) == Counter({job_key(job, KEY): 1 for job in jobs})


def test_half_written_last_line_resumes_without_losing_a_job(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    run_sweep(sweep_jobs.record_call, jobs[:3], log, key=KEY)
    line = json.dumps({KEY_FIELD: job_key(jobs[3], KEY), "setting": "a", "seed": 3, "value": 0.5}) + "\n"
    with open(log, "a") as f:
        f.write(line[: len(line) // 2])
    with pytest.warns(UserWarning, match="incomplete"):
        results = run_sweep(sweep_jobs.record_call, jobs, log, key=KEY)
    assert results == expected(jobs)
    assert called(calls) == Counter({("a", seed): 1 for seed in range(4)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert logged(log) == Counter({job_key(job, KEY): 1 for job in jobs})


def test_failing_job_names_its_key_and_resume_retries_only_it(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    with pytest.raises(JobError, match=r'job \{"seed":2,"setting":"a"\} failed: RuntimeError: seed 2 fails') as info:
        run_sweep(sweep_jobs.fail_on_seed, jobs, log, key=KEY)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert sorted(r["seed"] for r in read_jsonl(log)) == [0, 1]
    assert run_sweep(sweep_jobs.record_call, jobs, log, key=KEY) == expected(jobs)
    assert called(calls) == Counter({("a", seed): 1 for seed in range(4)})


def test_two_local_workers_give_the_results_of_one(tmp_path):
    one_calls, two_calls = tmp_path / "one.txt", tmp_path / "two.txt"
    one = run_sweep(sweep_jobs.record_call, make_jobs(one_calls), tmp_path / "one.jsonl", key=KEY)
    two = run_sweep(sweep_jobs.record_call, make_jobs(two_calls), tmp_path / "two.jsonl", key=KEY, workers=2,
                    progress=True)
    assert one == two == expected(make_jobs(one_calls))
    assert {pid for *_, pid in sweep_jobs.calls(one_calls)} == {os.getpid()}
    pool_pids = {pid for *_, pid in sweep_jobs.calls(two_calls)}
    assert os.getpid() not in pool_pids and 1 <= len(pool_pids) <= 2
    assert called(two_calls) == called(one_calls)


def test_failing_job_in_a_worker_process_drains_the_pool(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    with pytest.raises(JobError, match=r'job \{"seed":2,"setting":"a"\} failed: RuntimeError: seed 2 fails') as info:
        run_sweep(sweep_jobs.fail_on_seed, jobs, log, key=KEY, workers=2)
    assert "in fail_on_seed" in str(info.value.__cause__)  # the worker's traceback
    assert {0, 1} <= {r["seed"] for r in read_jsonl(log)} <= {0, 1, 3}
    assert run_sweep(sweep_jobs.record_call, jobs, log, key=KEY) == expected(jobs)
    assert called(calls) == Counter({("a", seed): 1 for seed in range(4)})


def test_a_killed_local_worker_has_its_job_run_again_and_every_other_job_recorded_once(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(6))
    results = run_sweep(sweep_jobs.kill_once_on_seed, jobs, log, key=KEY, workers=2)
    assert (tmp_path / "calls.killed").exists()  # a worker did die in the middle of seed 2
    assert results == expected(jobs)
    assert logged(log) == Counter({job_key(job, KEY): 1 for job in jobs})
    assert called(calls)[("a", sweep_jobs.KILL_SEED)] == 1  # the killed attempt never got to record


class _RefusesOnce:
    """A process pool whose third submit finds it broken, as when a worker died between two submits."""

    submits = 0
    pool_class = cf.ProcessPoolExecutor

    def __init__(self, *args, **kwargs):
        self._pool = self.pool_class(*args, **kwargs)

    def submit(self, *args, **kwargs):
        type(self).submits += 1
        if type(self).submits == 3:
            raise cf.process.BrokenProcessPool("a child process terminated abruptly")
        return self._pool.submit(*args, **kwargs)

    def shutdown(self, *args, **kwargs):
        self._pool.shutdown(*args, **kwargs)


def test_a_pool_found_broken_at_submit_is_started_again_without_failing_a_job(tmp_path, monkeypatch):
    from torchrl_aui.experiments import sweep

    monkeypatch.setattr(sweep.cf, "ProcessPoolExecutor", _RefusesOnce)
    jobs = [{"setting": "a", "seed": s} for s in range(4)]
    records = run_sweep(example_job, jobs, tmp_path / "sweep.jsonl", workers=2)
    assert [r["seed"] for r in records] == [0, 1, 2, 3] and _RefusesOnce.submits == 5


def test_a_job_that_kills_its_worker_twice_fails_by_its_key_and_a_rerun_runs_only_it(tmp_path):
    calls, log = tmp_path / "calls.txt", tmp_path / "sweep.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    with pytest.raises(JobError, match=r'job \{"seed":\d,"setting":"a"\} failed: a worker process died'):
        run_sweep(sweep_jobs.kill_on_seed, jobs, log, key=KEY, workers=2)  # seed 2, or one in flight beside it
    done = {r["seed"] for r in read_jsonl(log)}
    # seed 2 starts when seed 0 or 1 has finished; the other may still be in flight at both kills, and is lost
    assert sweep_jobs.KILL_SEED not in done and done & {0, 1} and done <= {0, 1, 3}
    before = called(calls)
    assert run_sweep(sweep_jobs.record_call, jobs, log, key=KEY) == expected(jobs)
    assert called(calls) - before == Counter({("a", seed): 1 for seed in range(4) if seed not in done})
    assert logged(log) == Counter({job_key(job, KEY): 1 for job in jobs})


@pytest.fixture
def ray(monkeypatch):
    """Ray, with this folder importable by its workers; shut down after the test."""
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [TESTS, os.environ.get("PYTHONPATH")])))
    yield ray
    ray.shutdown()


QUIET_RAY = {"logging_level": "ERROR", "log_to_driver": False}


def test_a_killed_ray_worker_has_its_task_retried(tmp_path, ray):
    calls, log = tmp_path / "calls.txt", tmp_path / "ray.jsonl"
    jobs = make_jobs(calls, settings=("a",), seeds=range(4))
    results = run_sweep(sweep_jobs.kill_once_on_seed, jobs, log, key=KEY, backend="ray", workers=2,
                        ray_init=QUIET_RAY)
    assert (tmp_path / "calls.killed").exists()
    assert results == expected(jobs)
    assert logged(log) == Counter({job_key(job, KEY): 1 for job in jobs})


def test_ray_backend_gives_the_local_results(tmp_path, ray):
    calls, log = tmp_path / "calls.txt", tmp_path / "ray.jsonl"
    jobs = make_jobs(calls, seeds=range(2))
    results = run_sweep(sweep_jobs.record_call, jobs, log, key=KEY, backend="ray", workers=2, ray_init=QUIET_RAY)
    assert not ray.is_initialized()  # the runner shut down the instance it started
    assert results == expected(jobs)
    assert os.getpid() not in {pid for *_, pid in sweep_jobs.calls(calls)}
    assert run_sweep(sweep_jobs.record_call, jobs, log, key=KEY, backend="ray") == results  # nothing to run
    assert not ray.is_initialized() and called(calls) == Counter({(j["setting"], j["seed"]): 1 for j in jobs})


@pytest.mark.parametrize("kwargs, error, match", [
    ({"backend": "dask"}, ValueError, "unknown sweep backend 'dask'; known: 'local', 'ray'"),
    ({"workers": 0}, ValueError, "workers must be an integer >= 1, got 0"),
    ({"workers": 1.5}, ValueError, "got 1.5"),
    ({"workers": True}, ValueError, "got True"),
    ({"address": "auto"}, ValueError, "address 'auto' is for the 'ray' backend, not 'local'"),
    ({"ray_init": "num_cpus=2"}, TypeError, "ray_init must be a dict"),
])
def test_bad_runner_settings_are_named(kwargs, error, match):
    with pytest.raises(error, match=match):
        SweepRunner(**kwargs)


@pytest.mark.parametrize("jobs, key, error, match", [
    ([{"seed": 0}, {"seed": 1}, {"seed": 0}], None, ValueError, r'jobs 0 and 2 have the same key \{"seed":0\}'),
    ([{"seed": 0, "out": "x"}, {"seed": 0, "out": "y"}], ("seed",), ValueError, "jobs 0 and 1 have the same key"),
    ([{"seed": 0}, {"seed": {1, 2}}], None, TypeError, r"job 1: job \{'seed': \{1, 2\}\} is not JSON-serialisable"),
    ([{"seed": float("nan")}], None, TypeError, "job 0: .* is not JSON-serialisable"),
    ([3], None, TypeError, "job 0: a job must be a dict, got int 3"),
    ([{"seed": 0}], ("seed", "gate"), KeyError, r"job 0: job \{'seed': 0\} lacks the key fields \['gate'\]"),
    ([{"seed": 0}], lambda job: job["seed"], TypeError, r"returned int 0, not a string"),
])
def test_bad_jobs_are_named(tmp_path, jobs, key, error, match):
    with pytest.raises(error, match=match):
        run_sweep(example_job, jobs, tmp_path / "sweep.jsonl", key=key)
    assert not (tmp_path / "sweep.jsonl").exists()


def test_bad_functions_and_results_are_named(tmp_path):
    log = tmp_path / "sweep.jsonl"
    with pytest.raises(TypeError, match="cannot be sent to spawned worker processes .* top-level function"):
        run_sweep(lambda job: {}, [{"seed": 0}], log, workers=2)
    with pytest.raises(TypeError, match="fn must be a function of one job, got 3"):
        run_sweep(3, [{"seed": 0}], log)
    with pytest.raises(TypeError, match=r'job \{"seed":0\} returned a result that is not JSON-serialisable'):
        run_sweep(sweep_jobs.returns_a_set, [{"seed": 0}], log)
    with pytest.raises(TypeError, match=r'job \{"seed":0\} returned list \[1\], not a dict'):
        run_sweep(lambda job: [1], [{"seed": 0}], log)
    with pytest.raises(ValueError, match="returned a 'job_key' field"):
        run_sweep(lambda job: {KEY_FIELD: "x"}, [{"seed": 0}], log)
    assert read_jsonl(log) == []


def test_a_log_record_without_a_key_is_an_error_naming_its_line(tmp_path):
    log = tmp_path / "sweep.jsonl"
    log.write_text(json.dumps({"setting": "a", "seed": 0, "value": 1.0}) + "\n")
    with pytest.raises(LoadError, match=r"sweep\.jsonl, line 1: the record has no 'job_key'"):
        run_sweep(example_job, [{"setting": "a", "seed": 0}], log)


def test_log_records_without_a_key_count_by_their_key_fields(tmp_path):
    log = tmp_path / "sweep.jsonl"
    old = {"setting": "a", "seed": 0, "value": 1.0}  # written before the experiment used the runner
    log.write_text(json.dumps(old) + "\n")
    jobs = [{"setting": "a", "seed": s} for s in (0, 1)]
    results = run_sweep(example_job, jobs, log, key=KEY)
    assert results[0] == {KEY_FIELD: '{"seed":0,"setting":"a"}', **old}
    assert results[1] == {KEY_FIELD: '{"seed":1,"setting":"a"}', **example_job(jobs[1])}
    assert len(read_jsonl(log)) == 2
    with open(log, "a") as f:
        f.write(json.dumps({"other": 1}) + "\n")
    with pytest.raises(LoadError, match=r"line 3: the record has no 'job_key' nor the key fields"):
        run_sweep(example_job, jobs, log, key=KEY)


@pytest.mark.parametrize("line, match", [
    ("[1, 2, 3]", "line 2: a record is a JSON object, got list"),
    ('{"job_key": 3, "seed": 1, "value": 0.5}', "line 2: 'job_key' must be a string, got int"),
    ('{"job_key": "{\\"seed\\":1,\\"gate\\":\\"x\\"}", "seed": 1, "value": 0.5}', "line 2: unknown job key"),
    ('{"job_key": "{\\"seed\\":1,\\"setting\\":\\"a\\"}", "seed": "1", "value": 0.5}',
     "line 2: field 'seed' must be int, got str"),
    ('{"job_key": "{\\"seed\\":1,\\"setting\\":\\"a\\"}", "seed": 1}', "line 2: the record lacks its field 'value'"),
])
def test_every_record_read_back_is_checked(tmp_path, line, match):
    log = tmp_path / "sweep.jsonl"
    jobs = [{"setting": "a", "seed": s} for s in (0, 1)]
    run_sweep(example_job, jobs[:1], log, key=KEY)
    with open(log, "a") as f:
        f.write(line + "\n")
    with pytest.raises(LoadError, match=match):
        SweepRunner().run(example_job, jobs, log, key=KEY, schema={"seed": int, "value": float})


def test_a_half_written_last_line_is_skipped_and_its_job_written_again(tmp_path):
    log = tmp_path / "sweep.jsonl"
    jobs = [{"setting": "a", "seed": s} for s in (0, 1)]
    run_sweep(example_job, jobs, log, key=KEY)
    data = log.read_bytes()
    log.write_bytes(data[: len(data) - 10])  # a crash in the middle of the last record
    with pytest.warns(UserWarning, match="incomplete"):
        results = SweepRunner().run(example_job, jobs, log, key=KEY, schema={"seed": int, "value": float})
    assert [r["seed"] for r in results] == [0, 1] and len(read_jsonl(log)) == 2


def test_run_sweep_passes_imports_schema_and_guard(tmp_path, monkeypatch):
    monkeypatch.delitem(sys.modules, "sweep_plugin", raising=False)
    monkeypatch.setattr(sweep_jobs, "REGISTERED", {})
    guarded = []
    results = run_sweep(sweep_jobs.uses_the_plugin, [{"seed": 0}], tmp_path / "log.jsonl", imports=["sweep_plugin"],
                        schema={"seed": int, "value": float}, guard=lambda: guarded.append(1))
    assert results[0]["value"] == 41.5 and guarded
    with pytest.raises(LoadError, match="value"):
        run_sweep(sweep_jobs.uses_the_plugin, [{"seed": 0}], tmp_path / "log.jsonl", schema={"seed": int, "value": str})


@pytest.mark.parametrize("workers", [1, 2])
def test_imports_run_in_the_driver_and_on_every_worker(tmp_path, workers, monkeypatch):
    monkeypatch.delitem(sys.modules, "sweep_plugin", raising=False)
    monkeypatch.setattr(sweep_jobs, "REGISTERED", {})
    runner = SweepRunner(workers=workers, imports=["sweep_plugin"])
    assert sweep_jobs.REGISTERED == {"plugin": 41.5}  # the driver imported it
    results = runner.run(sweep_jobs.uses_the_plugin, [{"seed": s} for s in range(3)], tmp_path / "log.jsonl")
    assert [r["value"] for r in results] == [41.5] * 3  # a spawned worker has it only by importing it
    assert ({r["pid"] for r in results} == {os.getpid()}) == (workers == 1)
    with pytest.raises(ModuleNotFoundError, match="no_such_plugin"):
        SweepRunner(imports=["no_such_plugin"])
    with pytest.raises(TypeError, match="a list of module names"):
        SweepRunner(imports="sweep_plugin")


def test_ray_missing_tells_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        run_sweep(example_job, [{"seed": 0}], tmp_path / "sweep.jsonl", backend="ray")


class FakeRay:
    def __init__(self, initialized=False):
        self.initialized, self.calls = initialized, []

    def is_initialized(self):
        return self.initialized

    def init(self, **kwargs):
        self.calls.append(kwargs)


@pytest.mark.parametrize("address, initialized, started, calls", [
    (None, False, True, [{"num_cpus": 3, "include_dashboard": False, "runtime_env": {"env_vars": {}}}]),
    ("ray://head:10001", False, True, [{"address": "ray://head:10001", "runtime_env": {"env_vars": {}}}]),
    ("auto", True, False, []),
])
def test_ray_joins_a_cluster_or_starts_a_local_instance(address, initialized, started, calls):
    ray = FakeRay(initialized)
    assert _start_ray(ray, 3, address, {"runtime_env": {"env_vars": {}}}) is started
    assert ray.calls == calls


def test_runner_flags():
    parser = SweepRunner.add_arguments(argparse.ArgumentParser())
    runner = SweepRunner.from_args(parser.parse_args(["--backend", "ray", "--workers", "4", "--address", "auto"]))
    assert runner == SweepRunner(backend="ray", workers=4, address="auto", progress=True)
    assert SweepRunner.from_args(parser.parse_args([]), progress=False) == SweepRunner()
    assert SweepRunner.from_args(parser.parse_args(["--import", "sweep_plugin"])).imports == ("sweep_plugin",)
