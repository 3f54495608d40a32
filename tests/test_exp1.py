"""Experiment I as a library: the call and the script agree, Ray and local agree, sweeps resume (old logs too)."""
from __future__ import annotations

import csv
import json
import os
import shutil
import warnings
from collections import Counter
from pathlib import Path

import pytest
import torch
from conftest import ROOT, load_script

import torchrl_aui.experiments.exp1 as exp1_lib
from torchrl_aui.experiments import JobError, SweepRunner, pretrained, run_episode, run_exp1
from torchrl_aui.experiments.exp1 import EPISODE_KEY, TABLE_COLUMNS, gate_family, plan_ages
from torchrl_aui.experiments.options import parse_planner
from torchrl_aui.experiments.pretrained import pretrained_gate
from torchrl_aui.experiments.sweep import KEY_FIELD
from torchrl_aui.gates import FSA
from torchrl_aui.io import read_jsonl

TESTS = str(Path(__file__).resolve().parent)
GATES = ["nskip:n=2", "fsa:c=0.9"]
SEEDS = [0, 1]
TIMES = ("wall", "plan_time", "gate_time")


def register_tiny_task():
    """Ray workers' setup hook: importing this module imports conftest, which registers the tiny task."""


def steady(records: list[dict]) -> list[dict]:
    """The records without their timings (what two runs of the same episodes share)."""
    return [{k: v for k, v in r.items() if k not in TIMES} for r in records]


def table_without_times(path: Path) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall [s]"} for row in csv.DictReader(open(path))]


def recording(calls: list, fail_after: int | None = None):
    """A job function that runs :func:`run_episode` and records each job, raising once ``fail_after`` ran."""
    def fn(job):
        if fail_after is not None and len(calls) >= fail_after:
            raise RuntimeError("interrupted")
        calls.append((job["spec"], job["seed"]))
        return run_episode(job)
    return fn


@pytest.fixture(scope="module")
def local_sweep(checkpoint, tmp_path_factory):
    """The 2-setting x 2-seed sweep, run by the library call in this process."""
    return run_exp1(checkpoint, GATES, SEEDS, out=tmp_path_factory.mktemp("local"))


def test_the_library_call_and_the_script_write_the_same_table(checkpoint, local_sweep, tmp_path, examples, capsys):
    script = load_script("examples", "exp1")
    script.main(["--checkpoint", checkpoint, "--gates", *GATES, "--seeds", "0", "1", "--out", str(tmp_path)])
    out = local_sweep.paths[0].parent
    assert [p.name for p in local_sweep.paths] == ["table.csv", "table.md", "reward_vs_replanning.png",
                                                   "trajectory_quality.png", "gate_scores.png"]
    assert table_without_times(tmp_path / "table.csv") == table_without_times(out / "table.csv")
    assert list(csv.DictReader(open(out / "table.csv")))[0].keys() == set(TABLE_COLUMNS)
    assert steady(read_jsonl(tmp_path / "episodes.jsonl")) == steady(local_sweep.records)
    assert [(r["Method"], r["seeds"]) for r in local_sweep.rows] == [("NSKIP2", 2), ("FSA0.90", 2)]
    assert "| NSKIP2 | 2 | " in capsys.readouterr().out
    with pytest.raises(SystemExit):
        script.main(["--help"])
    assert "python examples/exp1.py --checkpoint" in capsys.readouterr().out


def test_ray_gives_the_local_rewards(checkpoint, local_sweep, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [TESTS, os.environ.get("PYTHONPATH")])))
    runner = SweepRunner(backend="ray", workers=2, ray_init={
        "logging_level": "ERROR", "log_to_driver": False,
        "runtime_env": {"worker_process_setup_hook": "test_exp1.register_tiny_task"}})
    try:
        result = run_exp1(checkpoint, GATES, SEEDS, out=tmp_path, runner=runner, plots=False)
    finally:
        ray.shutdown()
    assert [(r["spec"], r["seed"]) for r in result.records] == [(g, s) for g in GATES for s in SEEDS]
    assert [r["reward"] for r in result.records] == [r["reward"] for r in local_sweep.records]
    assert steady(result.records) == steady(local_sweep.records)
    assert [p.name for p in result.paths] == ["table.csv", "table.md"]


def test_an_interrupted_sweep_resumes_without_loss_or_repeat(checkpoint, local_sweep, tmp_path, monkeypatch):
    log = tmp_path / "episodes.jsonl"
    first, second = [], []
    monkeypatch.setattr(exp1_lib, "run_episode", recording(first, fail_after=2))
    with pytest.raises(JobError, match="failed: RuntimeError: interrupted"):
        run_exp1(checkpoint, GATES, SEEDS, out=tmp_path)
    assert first == [("nskip:n=2", 0), ("nskip:n=2", 1)]
    finished = log.read_text()
    with open(log, "a") as f:  # and then a kill while the next record was written
        f.write(json.dumps(local_sweep.records[2])[:60])
    monkeypatch.setattr(exp1_lib, "run_episode", recording(second))
    with pytest.warns(UserWarning, match="incomplete"):
        result = run_exp1(checkpoint, GATES, SEEDS, out=tmp_path)
    assert second == [("fsa:c=0.9", 0), ("fsa:c=0.9", 1)]
    assert log.read_text().startswith(finished)
    assert Counter(r[KEY_FIELD] for r in read_jsonl(log)) == Counter({r[KEY_FIELD]: 1 for r in result.records})
    assert steady(result.records) == steady(local_sweep.records)
    assert run_exp1(checkpoint, GATES, SEEDS, out=tmp_path).records == result.records
    assert len(second) == 2


def test_a_log_of_the_old_script_resumes(checkpoint, local_sweep, tmp_path, monkeypatch):
    log = tmp_path / "episodes.jsonl"
    old = [{k: v for k, v in r.items() if k != KEY_FIELD} for r in local_sweep.records[:3]]
    del old[0]["planner"]  # the oldest logs have no planner field: the preset's planner
    log.write_text("".join(json.dumps(r) + "\n" for r in old))
    written = log.read_text()
    calls = []
    monkeypatch.setattr(exp1_lib, "run_episode", recording(calls))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = run_exp1(checkpoint, GATES, SEEDS, out=tmp_path)
    assert calls == [("fsa:c=0.9", 1)]
    assert log.read_text().startswith(written)  # the old records stay as they are
    assert steady(result.records)[1:] == steady(local_sweep.records)[1:]
    assert [row["seeds"] for row in result.rows] == [2, 2]
    run_exp1(checkpoint, GATES, SEEDS, out=tmp_path)
    assert len(calls) == 1 and len(read_jsonl(log)) == 4
    with pytest.raises(ValueError, match=r"another planner config \(\{\}\) than \{\"elites\": 3"):
        run_exp1(checkpoint, GATES, SEEDS, out=tmp_path, planner={"population": 12, "elites": 3})


@pytest.mark.parametrize("log", sorted((ROOT / "docs" / "results").glob("exp1*/episodes.jsonl")),
                         ids=lambda p: p.parent.name)
def test_every_committed_log_counts_as_finished(log, tmp_path):
    copy = tmp_path / "episodes.jsonl"
    shutil.copy(log, copy)
    records = read_jsonl(copy, repair=False)
    jobs = [dict(zip(EPISODE_KEY, k)) for k in dict.fromkeys((r["spec"], r["seed"]) for r in records)]

    def never(job):
        raise AssertionError(f"{job} ran again")

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        done = SweepRunner(progress=False).run(never, jobs, copy, key=EPISODE_KEY)
    assert [(r["spec"], r["seed"]) for r in done] == [(j["spec"], j["seed"]) for j in jobs]


def test_gates_learn_from_the_pretraining_data_without_its_random_episode(checkpoint):
    loaded = pretrained(checkpoint)
    planned = loaded.buffer[loaded.preset.task_horizon:]
    gate = pretrained_gate("fsa:c=0.9", checkpoint)
    old = FSA(0.5).calibrate_from_model(loaded.model, planned["observation"], planned["action"],
                                        planned["next", "observation"])  # the earlier script's calibration
    assert gate.errors.numel() == loaded.buffer.shape[0] - loaded.preset.task_horizon > 0
    assert torch.equal(gate.errors, old.errors)
    assert pretrained(checkpoint) is loaded


def test_planner_overrides_and_bad_input_are_named(checkpoint, tmp_path):
    assert parse_planner(["population=12", "elites=3,alpha=0.5"]) == {"population": 12, "elites": 3, "alpha": 0.5}
    record = run_episode({"checkpoint": checkpoint, "spec": "nskip:n=3", "seed": 0, "planner": {"plan_horizon": 5}})
    assert record["planner"] == {"plan_horizon": 5} and len(record["err_sum"]) == 5
    assert record["replanned"] == "1000" * 7 + "10"
    with pytest.raises(ValueError, match=r"unknown planner field\(s\) \['hidden'\]; known: plan_horizon, "):
        parse_planner(["hidden=3"])
    with pytest.raises(ValueError, match=r"planner field 'population' must be a number, got 'many'"):
        parse_planner("population=many")
    with pytest.raises(ValueError, match="expected key=value"):
        parse_planner(["population"])
    with pytest.raises(KeyError, match=r"needs \['seed'\]"):
        run_episode({"checkpoint": checkpoint, "spec": "baseline"})
    with pytest.raises(TypeError, match="not a count"):
        run_exp1(checkpoint, GATES, 2, out=tmp_path)
    with pytest.raises(ValueError, match=r"seeds must be distinct integers.*\[0, 0\]"):
        run_exp1(checkpoint, GATES, [0, 0], out=tmp_path)
    with pytest.raises(ValueError, match=r"\['baseline'\] are given twice"):
        run_exp1(checkpoint, ["baseline", "baseline"], SEEDS, out=tmp_path)
    with pytest.raises(KeyError, match="unknown gate 'nope'"):
        run_exp1(checkpoint, ["nope:x=1"], SEEDS, out=tmp_path)
    with pytest.raises(ValueError, match="no default sweep for task 'test_point1d'"):
        run_exp1(checkpoint, None, SEEDS, out=tmp_path)
    assert not (tmp_path / "episodes.jsonl").exists()


def test_families_and_plan_ages():
    assert plan_ages("1001010") == [0, 1, 2, 3, 1, 2, 1]
    assert gate_family("baseline") == gate_family("nskip:n=9") == "nskip"
    assert gate_family("bicho:beta=64,lookahead=20") == gate_family("bicho:lookahead=20,beta=4") == "bicho:lookahead=20"
    assert gate_family("gap:beta=1,lookahead=10,two_sided=true") == "gap:lookahead=10,two_sided=True"


def test_episode_jobs_carry_a_device_only_when_it_is_not_the_cpu():
    from torchrl_aui.experiments.exp1 import EPISODE_KEY, episode_jobs

    cpu = episode_jobs("m.pt", ["baseline"], [0])
    cuda = episode_jobs("m.pt", ["baseline"], [0], device="cuda")
    assert "device" not in cpu[0] and cuda[0]["device"] == "cuda"
    assert "device" not in EPISODE_KEY  # a log written on one device is read back on another
    assert {k: v for k, v in cuda[0].items() if k != "device"} == cpu[0]


def test_a_budget_is_burnt_in_once_per_process_and_every_seed_starts_from_the_same_controller(checkpoint, tmp_path):
    job = {"checkpoint": checkpoint, "spec": "spread:budget=0.3,budget_min_scores=3", "seed": 1, "burn_in": 2}
    exp1_lib._BURNED.clear()
    alone = run_episode(job)
    assert len(exp1_lib._BURNED) == 1 and alone["burn_in"] == 2
    run_episode({**job, "seed": 0})  # loads the kept controller
    again = run_episode(job)
    assert steady([again]) == steady([alone])
    assert run_episode({"checkpoint": checkpoint, "spec": "nskip:n=2", "seed": 1, "burn_in": 2})["burn_in"] == 0
    result = run_exp1(checkpoint, ["spread:budget=0.3,budget_min_scores=3"], [0], out=tmp_path, burn_in=1,
                      plots=False)
    assert result.records[0]["burn_in"] == 1
    with pytest.raises(ValueError, match="burnt in for \\[1\\] episodes, not 2"):
        run_exp1(checkpoint, ["spread:budget=0.3,budget_min_scores=3"], [0, 1], out=tmp_path, burn_in=2)
    with pytest.raises(ValueError, match="burn_in must be an integer >= 0"):
        run_episode({**job, "burn_in": -1})


def test_an_episode_with_a_refresh_records_what_the_refresh_did(checkpoint):
    job = {"checkpoint": checkpoint, "spec": "nskip:n=5", "seed": 0}
    plain = run_episode(job)
    graded = run_episode({**job, "refresh": {"gate": "nskip:n=1", "population": 4, "elites": 2, "iterations": 1}})
    assert "refreshed" not in plain and "refresh" not in plain
    assert graded["refresh"] == {"gate": "nskip:n=1", "population": 4, "elites": 2, "iterations": 1}
    refreshed = [c == "1" for c in graded["refreshed"]]
    replanned = [c == "1" for c in graded["replanned"]]
    assert len(refreshed) == graded["steps"] and not any(a and b for a, b in zip(refreshed, replanned))
    assert graded["refreshes"] == sum(refreshed) > 0 and graded["replans"] == 1  # refreshed every other step
    assert 0 < graded["refresh_flops"] and graded["plan_flops"] < plain["plan_flops"]
    with pytest.raises(ValueError, match="refresh must be"):
        run_episode({**job, "refresh": "nskip:n=1"})
