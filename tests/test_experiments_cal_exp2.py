"""The calibration experiment and Experiment II as library calls, on the tiny task."""
from __future__ import annotations

import json
import shutil

import pytest
import torch
from conftest import load_script

import torchrl_aui.experiments.calibration as calibration
import torchrl_aui.experiments.exp2 as exp2
from torchrl_aui.analysis import MissingRunsError
from torchrl_aui.experiments import CalibrationTable, Exp2Report, calibrate_gates, exp2_report, run_exp2
from torchrl_aui.experiments.calibration import read_calibration
from torchrl_aui.experiments.paper_online import paper_online_row
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import GATES, make_gate
from torchrl_aui.io import LoadError, read_jsonl
from torchrl_aui.tasks import make_env
from torchrl_aui.factory import make_planner
from torchrl_aui.training import load_pretrained

SIZES = dict(episodes=1, iterations=3, check_episodes=2)


def _no_job(job):
    raise AssertionError(f"job {job['spec']} at {job['target']} ran again")


def test_calibrate_nskip_and_fsa_then_resume(checkpoint, tmp_path, monkeypatch):
    table = calibrate_gates(checkpoint, ["nskip", "fsa"], [0.5], out=tmp_path, **SIZES)
    assert isinstance(table, CalibrationTable) and [r["spec"] for r in table.records] == ["fsa", "nskip"]
    nskip = table.record("nskip", 0.5)
    assert nskip["threshold"] == 1 and nskip["check_rates"] == [0.5, 0.5] and nskip["within_5pp"]
    assert nskip["history"][0][0] == GATES["nskip"].initial_threshold
    row = "| NSKIP1 | 0.50 | 1 | 1 / 2 | 0.500 | 0.500 | 0.000 | 0.50-0.50 | yes |"
    assert row in (tmp_path / "calibration.md").read_text()

    fsa = table.record("fsa", 0.5)
    assert fsa["history"][0][0] == GATES["fsa"].initial_threshold == 0.5
    assert 0.0 < fsa["threshold"] <= 1.0 and abs(fsa["calibration_rate"] - 0.5) <= 0.1
    task, preset, model, buffer = load_pretrained(checkpoint)  # the check episode again, by hand
    gate = make_gate(("fsa", {"c": fsa["threshold"]}))
    gate.on_model_update(model, buffer[preset.task_horizon:])
    policy = GatedPlanner(make_planner(task, model, preset), gate)
    env = policy.prepare_env(make_env(task))
    env.set_seed(calibration.CHECK_SEED0)
    torch.manual_seed(calibration.CHECK_SEED0)
    env.rollout(preset.task_horizon, policy=policy)
    assert policy.replan_rate == fsa["check_rates"][0]

    saved = json.loads((tmp_path / "calibration.json").read_text())
    assert saved == table.records and all("job_key" not in r for r in saved)
    monkeypatch.setattr(calibration, "calibrate_job", _no_job)
    assert calibrate_gates(checkpoint, ["nskip", "fsa"], [0.5], out=tmp_path, **SIZES).records == table.records
    ran = []
    monkeypatch.setattr(calibration, "calibrate_job", lambda job: ran.append(job["target"]) or {
        **nskip, "target": job["target"]})
    again = calibrate_gates(checkpoint, ["nskip"], [0.5, 0.25], out=tmp_path, **SIZES)
    assert ran == [0.25] and len(again.records) == 3 and len(read_jsonl(tmp_path / "calibration.jsonl")) == 3


def test_fsa_below_its_reachable_rate_stops_at_c_1(checkpoint, tmp_path):
    """The secant step past FSA's percentile range (c > 1) is dropped instead of failing the job."""
    (record,) = calibrate_gates(checkpoint, ["fsa"], [0.1], out=tmp_path, **SIZES).records
    assert [t for t, _ in record["history"]] == [0.5, 1.0] and record["threshold"] == 1.0
    assert not record["within_5pp"]


def test_a_log_of_the_old_script_resumes(checkpoint, tmp_path, monkeypatch):
    old = [{"spec": spec, "gate": gate, "target": 0.5, "threshold": t, "calibration_rate": 0.5,
            "calibration_episodes": 6, "check_rate": 0.5, "check_rates": [0.5, 0.5], "check_rewards": [-1.0, -2.0],
            "within_5pp": True, "history": [[t, 0.5]]}
           for spec, gate, t in (("nskip", "NSKIP1", 1), ("fut:lookahead=1", "FUT01β1.5", 1.5))]
    log = tmp_path / "calibration.jsonl"
    log.write_text("".join(json.dumps(r) + "\n" for r in old) + '{"spec": "cb", "tar')  # and a line cut by a crash
    monkeypatch.setattr(calibration, "calibrate_job", _no_job)
    with pytest.warns(UserWarning, match="incomplete") as caught:
        table = calibrate_gates(checkpoint, ["nskip"], [0.5], out=tmp_path, **SIZES)
    assert not [w for w in caught if "job_key" in str(w.message)]
    assert table.records == sorted(old, key=lambda r: r["spec"])  # the whole log's table, as before
    assert read_jsonl(log) == old  # the old records stay as they were; the cut line is gone
    assert read_calibration(log) == table.records


def test_calibrate_gates_refuses_bad_input(checkpoint, tmp_path):
    def calibrate(gates=("nskip",), targets=(0.5,), **kwargs):
        return calibrate_gates(checkpoint, list(gates), targets, out=tmp_path, **{**SIZES, **kwargs})

    with pytest.raises(ValueError, match="sets 'n', the threshold that calibration chooses; "
                                         "leave it out, e.g. 'nskip'"):
        calibrate(["nskip:n=2"])
    with pytest.raises(ValueError, match=r"sets 'beta'.*'fut:lookahead=1'"):
        calibrate(["fut:beta=2,lookahead=1"])
    with pytest.raises(KeyError, match="unknown gate 'nope'; known gates"):
        calibrate(["nope"])
    with pytest.raises(ValueError, match=r"in \(0, 1\], got 0"):
        calibrate(targets=[0])
    with pytest.raises(TypeError, match="targets must be a non-empty list"):
        calibrate(targets=0.5)
    with pytest.raises(ValueError, match=r"unknown planner field\(s\) \['hidden'\]; known: plan_horizon"):
        calibrate(planner={"hidden": 3})
    with pytest.raises(ValueError, match="elites must be in"):
        calibrate(planner={"elites": 1000})
    with pytest.raises(ValueError, match="check_episodes must be an integer >= 1, got 0"):
        calibrate(check_episodes=0)
    other = {"spec": "nskip", "target": 0.5, "planner": {"population": 9}}
    (tmp_path / "calibration.jsonl").write_text(json.dumps(other) + "\n")
    with pytest.raises(ValueError, match=r"another planner config \(\{\"population\": 9\}\) than \{\}; use another out folder"):
        calibrate()


def test_calibrate_script_flags(checkpoint, tmp_path, examples, capsys):
    script = load_script("examples", "calibrate")
    script.main(["--checkpoint", checkpoint, "--gates", "nskip", "--targets", "0.5", "--episodes", "1",
                 "--iterations", "2", "--check-episodes", "1", "--set", "population=12,elites=3",
                 "--out", str(tmp_path)])
    (record,) = json.loads((tmp_path / "calibration.json").read_text())
    assert record["planner"] == {"population": 12, "elites": 3} and record["check_rates"] == [0.5]
    assert "| NSKIP1 | 0.50 | 1 | 1 / 1 |" in capsys.readouterr().out
    script.main(["--checkpoint", checkpoint, "--gates", "nskip", "--targets", "0.25", "--episodes", "1",
                 "--iterations", "1", "--check-episodes", "3", "--set", "population=12", "elites=3",
                 "--out", str(tmp_path)])
    assert [len(r["check_rates"]) for r in json.loads((tmp_path / "calibration.json").read_text())] == [1, 3]


@pytest.mark.parametrize("name", ["calibrate", "exp2", "exp2_report"])
def test_every_script_help_shows_an_example(name, examples, capsys):
    with pytest.raises(SystemExit):
        load_script("examples", name).main(["--help"])
    assert f"python examples/{name}.py --" in capsys.readouterr().out


@pytest.fixture(scope="module")
def exp2_runs(tmp_path_factory):
    """Experiment II on the tiny task: 2 gates x 1 seed x 1 planner episode, 2 epochs of model fitting."""
    out = tmp_path_factory.mktemp("exp2")
    result = run_exp2("test_point1d", ["baseline", "nskip:n=2"], [0], episodes=1, out=out, overrides={"epochs": 2})
    return result


def test_run_exp2_and_its_report(exp2_runs, tmp_path, monkeypatch):
    out = exp2_runs.out
    assert json.loads((out / "experiment.json").read_text()) == exp2_runs.experiment == {
        "task": "test_point1d", "preset": "cpu", "episodes": 1, "seeds": [0],
        "methods": {"Baseline": "baseline", "NSKIP2": "nskip:n=2"}, "overrides": {"epochs": 2}}
    assert [(r["label"], r["seed"]) for r in exp2_runs.records] == [("Baseline", 0), ("NSKIP2", 0)]
    assert exp2_runs.records[0]["replan_rate"] == 1.0 and exp2_runs.records[1]["replan_rate"] == pytest.approx(1 / 3)
    assert all((out / label / "seed0" / "checkpoint.pt").exists() for label in ("Baseline", "NSKIP2"))
    monkeypatch.setattr(exp2, "exp2_job", lambda job: pytest.fail(f"run {job['label']} ran again"))
    again = run_exp2("test_point1d", ["baseline", "nskip:n=2"], [0], episodes=1, out=out, overrides={"epochs": 2})
    assert again.records == exp2_runs.records

    report = exp2_runs.report(tmp_path)
    assert isinstance(report, Exp2Report) and [r["Method"] for r in report.rows] == ["Baseline", "NSKIP2"]
    assert report.row("Baseline")["compute vs baseline"] == 1.0
    assert report.row("NSKIP2")["RcPer"] == pytest.approx(1 / 3)
    base_flops = report.row("Baseline")["FLOPs per episode"]
    assert base_flops > 0 and report.row("Baseline")["FLOPs vs baseline"] == 1.0
    assert 0 < report.row("NSKIP2")["FLOPs vs baseline"] < 1  # one plan in three
    assert report.row("Baseline")["Δ 2nd half"] == 0.0  # the baseline against itself, episode 1 (of 1)
    nskip = report.row("NSKIP2")
    assert nskip["Rw 2nd half"] - report.row("Baseline")["Rw 2nd half"] == pytest.approx(nskip["Δ 2nd half"])
    lines = report.table_md.read_text().splitlines()
    assert lines[0].startswith("test_point1d, preset cpu, epochs=2, 1 planner episodes, seeds [0]; baseline mean")
    assert len(lines) == 4 + 2 and lines[4].startswith("| Baseline | ")
    assert lines[5].startswith("| NSKIP2 | ") and lines[5].endswith("| – | – | – | – |")  # no paper numbers
    assert report.figure.stat().st_size > 0 and len(report.table_csv.read_text().splitlines()) == 3
    with pytest.raises(ValueError, match=r"baseline 'PETS' is not among the runs' gates \['Baseline', 'NSKIP2'\]"):
        exp2_report(out, tmp_path, baseline="PETS")


def test_exp2_report_keeps_the_runs_it_remakes_from(exp2_runs, tmp_path):
    report = exp2_runs.report(tmp_path / "docs", keep_runs=True)
    kept = tmp_path / "docs" / "runs"
    assert sorted(p.relative_to(kept).as_posix() for p in kept.rglob("*") if p.is_file()) == [
        "Baseline/seed0/metrics.csv", "NSKIP2/seed0/metrics.csv", "experiment.json"]
    again = exp2_report(kept, tmp_path / "again", keep_runs=True)  # from the copy alone
    assert again.markdown == report.markdown and again.table_csv.read_text() == report.table_csv.read_text()
    assert (tmp_path / "again" / "runs" / "experiment.json").read_text() == (kept / "experiment.json").read_text()
    assert exp2_report(kept, tmp_path / "docs", keep_runs=True).markdown == report.markdown  # onto itself: no copy


def test_exp2_resumes_a_run_mid_way_and_extends_it(exp2_runs, tmp_path):
    out = tmp_path / "runs"
    shutil.copytree(exp2_runs.out, out)
    first = (out / "NSKIP2" / "seed0" / "metrics.csv").read_text().splitlines()
    result = run_exp2("test_point1d", ["nskip:n=2"], [0], episodes=2, out=out, overrides={"epochs": 2})
    rows = (out / "NSKIP2" / "seed0" / "metrics.csv").read_text().splitlines()
    assert len(first) == 1 + 2 and len(rows) == 1 + 3  # episodes 0-1 kept, 2 added
    assert [r.split(",")[:6] for r in rows[:3]] == [r.split(",")[:6] for r in first]  # up to the reward, error
    assert len(read_jsonl(out / "runs.jsonl")) == 3 and result.records[0]["episodes"] == 2


def test_exp2_in_stages_levels_the_runs_and_reports_the_last_finished_stage(exp2_runs, tmp_path, monkeypatch):
    out = tmp_path / "runs"
    shutil.copytree(exp2_runs.out, out)
    ran, job = [], exp2.exp2_job

    def logged(spec):
        if (spec["label"], spec["episodes"]) == ("NSKIP2", 3):
            raise KeyboardInterrupt  # the call is stopped in its second stage
        ran.append((spec["label"], spec["episodes"]))
        return job(spec)

    monkeypatch.setattr(exp2, "exp2_job", logged)
    with pytest.raises(KeyboardInterrupt):
        run_exp2("test_point1d", ["baseline", "nskip:n=2"], [0], episodes=3, out=out, overrides={"epochs": 2},
                 stage=1)
    assert ran == [("Baseline", 2), ("NSKIP2", 2), ("Baseline", 3)]  # every run to 2 before any to 3
    assert json.loads((out / "experiment.json").read_text())["episodes"] == 2  # the last stage both finished
    assert exp2_report(out, tmp_path / "report").markdown.startswith("test_point1d, preset cpu, epochs=2, 2 planner ")
    monkeypatch.setattr(exp2, "exp2_job", job)
    result = run_exp2("test_point1d", ["baseline", "nskip:n=2"], [0], episodes=3, out=out, overrides={"epochs": 2},
                      stage=2)  # both runs have 2: one stage, to 3
    assert [(r["label"], r["episodes"]) for r in result.records] == [("Baseline", 3), ("NSKIP2", 3)]
    assert json.loads((out / "experiment.json").read_text())["episodes"] == 3
    straight = tmp_path / "straight"
    shutil.copytree(exp2_runs.out, straight)
    run_exp2("test_point1d", ["nskip:n=2"], [0], episodes=3, out=straight, overrides={"epochs": 2})
    assert [r.split(",")[:6] for r in (out / "NSKIP2" / "seed0" / "metrics.csv").read_text().splitlines()] == [
        r.split(",")[:6] for r in (straight / "NSKIP2" / "seed0" / "metrics.csv").read_text().splitlines()]


def test_exp2_report_names_the_missing_runs(exp2_runs, tmp_path, examples):
    out = tmp_path / "runs"
    shutil.copytree(exp2_runs.out, out)
    experiment = json.loads((out / "experiment.json").read_text())
    (out / "experiment.json").write_text(json.dumps({**experiment, "seeds": [0, 1]}))
    with pytest.raises(MissingRunsError, match=r"incomplete runs: Baseline seed 1 \(0/1 planner episodes\); "
                                               r"NSKIP2 seed 1 \(0/1 planner episodes\)$"):
        exp2_report(out)
    with pytest.raises(SystemExit, match="exp2_report: incomplete runs: Baseline seed 1"):
        load_script("examples", "exp2_report").main(["--runs", str(out)])
    assert not (out / "report").exists()


def test_report_names_a_bad_metrics_file(exp2_runs, tmp_path):
    out = tmp_path / "runs"
    shutil.copytree(exp2_runs.out, out)
    path = out / "NSKIP2" / "seed0" / "metrics.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1].replace(lines[1].split(",")[1], "oops", 1), *lines[2:]]) + "\n")
    with pytest.raises(LoadError, match=r"NSKIP2/seed0/metrics.csv, line 2: column 'episode_reward' is not a number"):
        exp2_report(out)
    path.write_text("iteration,episode_reward\n0,1.0\n")
    with pytest.raises(LoadError, match=r"metrics.csv: no column \['steps'"):
        exp2_report(out)


def test_run_exp2_refuses_bad_input(exp2_runs, tmp_path):
    def run(gates=("baseline",), seeds=(0,), **kwargs):
        return run_exp2(kwargs.pop("task", "test_point1d"), list(gates), seeds, out=kwargs.pop("out", tmp_path),
                        **{"episodes": 1, **kwargs})

    with pytest.raises(TypeError, match=r"seeds must be a non-empty list of integers, e.g. \[0, 1, 2\], got 3"):
        run(seeds=3)
    with pytest.raises(ValueError, match="'nskip:n=2' and 'nskip:n=2' have the same label 'NSKIP2'"):
        run(gates=["nskip:n=2", "nskip:n=2"])
    with pytest.raises(ValueError, match=r"unknown preset field\(s\) \['hiden'\]; accepted: task_horizon"):
        run(overrides={"hiden": 16})
    with pytest.raises(KeyError, match="unknown task 'nope'"):
        run(task="nope")
    with pytest.raises(KeyError, match="unknown gate 'nope'"):
        run(gates=["nope:x=1"])
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
        run(episodes=0)
    with pytest.raises(ValueError, match=r"stage must be an integer >= 1 \(planner episodes per stage\), got 0"):
        run(stage=0)
    with pytest.raises(ValueError, match=r"another setting \(overrides: \{'epochs': 2\} there, \{\} now\)"):
        run(out=exp2_runs.out)


def test_exp2_script(tmp_path, examples, capsys):
    load_script("examples", "exp2").main(["--task", "test_point1d", "--episodes", "1", "--seeds", "0",
                                          "--gates", "nskip:n=2", "--set", "epochs=1", "--out", str(tmp_path)])
    assert json.loads((tmp_path / "experiment.json").read_text())["overrides"] == {"epochs": 1}
    assert "report with: python examples/exp2_report.py --runs" in capsys.readouterr().out
    load_script("examples", "exp2_report").main(["--runs", str(tmp_path), "--baseline", "NSKIP2"])
    assert "| NSKIP2 | " in capsys.readouterr().out


def test_paper_cp_block_by_our_labels():
    assert paper_online_row("pets_cartpole", "Baseline") == {
        "paper Rw": 181.68, "paper RcPer@Max": 1.0, "paper EpN@Max": 57, "paper RelEp#@Max": 58.0}
    assert set(paper_online_row("test_point1d", "Baseline").values()) == {None}


def test_exp2_killed_mid_run_resumes_to_the_same_numbers(tmp_path):
    """A straight run and one SIGKILLed after its second episode, then started again, log the same numbers."""
    import csv
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])}

    def command(out):
        return [sys.executable, "-m", "torchrl_aui", "exp2", "--import", "point1d_task", "--task", "test_point1d",
                "--episodes", "5", "--seeds", "0", "--gates", "spread:budget=0.3", "--set", "epochs=3",
                "--out", str(out)]

    subprocess.run(command(tmp_path / "A"), env=env, check=True, capture_output=True, timeout=600)
    metrics = tmp_path / "B" / "SPREAD@0.3" / "seed0" / "metrics.csv"
    proc = subprocess.Popen(command(tmp_path / "B"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 600
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3) and time.monotonic() < deadline:
        time.sleep(0.02)
    running = proc.poll() is None
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert running, "the run ended before it could be killed"
    logged = len(metrics.read_text().splitlines()) - 1
    assert 2 <= logged < 6
    again = subprocess.run(command(tmp_path / "B"), env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "took over the lock" in again.stderr

    def numbers(path):
        with open(path) as f:
            return [{k: v for k, v in row.items() if not k.endswith("_time")} for row in csv.DictReader(f)]

    straight = numbers(tmp_path / "A" / "SPREAD@0.3" / "seed0" / "metrics.csv")
    assert len(straight) == 6 and numbers(metrics) == straight
    decisions = [p / "SPREAD@0.3" / "seed0" / "decisions.jsonl" for p in (tmp_path / "A", tmp_path / "B")]
    assert decisions[0].read_text() == decisions[1].read_text()


def test_open_loop_error_is_zero_for_the_true_dynamics_and_grows_with_a_wrong_step():
    from conftest import TINY, LinearDynamics

    from torchrl_aui.experiments.diagnostics import open_loop_error

    actions = torch.rand(2, 12, 1) * 2 - 1
    obs = torch.cumsum(torch.cat([torch.zeros(2, 1, 1), 0.2 * actions[:, :-1]], 1), 1)
    data = {"observation": obs, "action": actions, "next_observation": obs + 0.2 * actions}
    exact = open_loop_error(LinearDynamics(1, dt=0.2), TINY, data, horizon=4, particles=1)
    assert exact.shape == (2 * (12 - 4 + 1), 4) and exact.abs().max() < 1e-6
    wrong = open_loop_error(LinearDynamics(1, dt=0.3), TINY, data, horizon=4, particles=1)
    cum = torch.stack([actions[e, t:t + 4, 0].cumsum(0) for e in range(2) for t in range(9)])
    assert torch.allclose(wrong, 0.1 * cum.abs(), atol=1e-5)
    with pytest.raises(ValueError, match="horizon must be in"):
        open_loop_error(LinearDynamics(1), TINY, data, horizon=13, particles=1)
