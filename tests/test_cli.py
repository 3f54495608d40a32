"""The torchrl-aui command: one spelling of the shared flags, the same results as the library, a new gate end to end."""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
import torch

from torchrl_aui.cli import COMMANDS, build_parser, main
from torchrl_aui.experiments import SweepRunner, run_exp1
from torchrl_aui.gates import GATES, ReplanGate, register_gate

TESTS = str(Path(__file__).resolve().parent)
ROOT = Path(TESTS).parent
GATES_SWEPT = ["nskip:n=2", "fsa:c=0.9"]


def table(path: Path) -> list[dict]:
    """A table.csv without its wall-time column (the one thing two runs of the same episodes differ in)."""
    return [{k: v for k, v in row.items() if k != "wall [s]"} for row in csv.DictReader(open(path))]


@pytest.mark.parametrize("script, command", [("exp1", "exp1"), ("exp2", "exp2"), ("calibrate", "calibrate"),
                                             ("exp2_report", "report")])
def test_an_example_script_uses_every_flag_its_command_takes(script, command):
    runner_flags = {a.dest for a in SweepRunner.add_arguments(argparse.ArgumentParser())._actions}
    flags = {a.dest for a in COMMANDS[command][0](argparse.ArgumentParser())._actions} - runner_flags
    source = (ROOT / "examples" / f"{script}.py").read_text()
    assert sorted(f for f in flags if f"args.{f}" not in source) == []


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_subcommand_help_shows_an_example(name, capsys):
    with pytest.raises(SystemExit) as info:
        main([name, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert f"example:\n  torchrl-aui {name} --" in out
    build_parser().parse_args(COMMANDS[name][3].split()[1:])  # the example itself parses


@pytest.mark.parametrize("name", [n for n in COMMANDS if n != "report"])
def test_seeds_is_a_list_gates_and_set_are_spelled_alike(name):
    required = {"exp1": ["--checkpoint", "m.pt"], "calibrate": ["--checkpoint", "m.pt"],
                "compare": ["--checkpoint", "m.pt"]}.get(name, [])
    args = build_parser().parse_args([name, *required, "--gates", "baseline", "nskip:n=3",
                                      "--set", "population=20", "--set", "elites=4"])
    assert args.gates == ["baseline", "nskip:n=3"] and args.sets == ["population=20", "elites=4"]
    if name != "calibrate":
        assert build_parser().parse_args([name, *required, "--seeds", "10"]).seeds == [10]  # seed 10, not 10 seeds
        with pytest.raises(SystemExit):  # the old singular spelling is not taken for --seeds
            build_parser().parse_args([name, *required, "--seed", "3"])


def test_the_command_is_installed():
    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "torchrl-aui"]
    assert script.value == "torchrl_aui.cli:main"
    out = subprocess.run([sys.executable, "-m", "torchrl_aui", "--help"], capture_output=True, text=True, check=True)
    assert "train, exp1, exp2, calibrate, compare, report" in out.stdout


def test_bad_input_exits_with_its_message(checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["exp1", "--checkpoint", checkpoint, "--gates", "baseline", "--seeds", "0", "--set", "hidden=3",
              "--out", str(tmp_path)])
    assert info.value.code == 2
    assert "torchrl-aui exp1: error: --set: unknown field 'hidden'; accepted: plan_horizon" in capsys.readouterr().err


@pytest.mark.parametrize("command, extra", [("exp1", ["--gates", "baseline", "--seeds", "0"]),
                                            ("compare", ["--nskip", "1", "--seeds", "0"]),
                                            ("calibrate", ["--gates", "fsa"])])
def test_a_missing_checkpoint_exits_with_its_message(command, extra, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main([command, "--checkpoint", str(tmp_path / "nosuch.pt"), *extra, "--out", str(tmp_path / "out")])
    assert info.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"torchrl-aui {command}: error: ") and "nosuch.pt" in last


def test_exp1_from_the_command_line_is_the_library_call(checkpoint, tmp_path):
    library = run_exp1(checkpoint, GATES_SWEPT, [0, 1], out=tmp_path / "library", plots=False)
    main(["exp1", "--checkpoint", checkpoint, "--gates", *GATES_SWEPT, "--seeds", "0", "1",
          "--out", str(tmp_path / "cli")])
    assert table(tmp_path / "cli" / "table.csv") == table(library.paths[0])


def test_exp1_under_ray_gives_the_local_rewards(checkpoint, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [TESTS, os.environ.get("PYTHONPATH")])))
    args = ["exp1", "--checkpoint", checkpoint, "--gates", *GATES_SWEPT, "--seeds", "0", "1"]
    main([*args, "--out", str(tmp_path / "local")])
    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    try:  # conftest registers the tiny task: the workers import it through --import
        main([*args, "--out", str(tmp_path / "ray"), "--backend", "ray", "--workers", "2", "--import", "conftest"])
    finally:
        ray.shutdown()

    def rewards(folder):
        return {(r["spec"], r["seed"]): r["reward"] for r in map(json.loads, open(tmp_path / folder / "episodes.jsonl"))}

    assert rewards("ray") == rewards("local") and len(rewards("local")) == 4


def test_train_runs_every_gate_and_seed(tmp_path, capsys):
    main(["train", "--task", "test_point1d", "--episodes", "1", "--seeds", "0", "1", "--logger", "none",
          "--set", "epochs=2", "--out", str(tmp_path / "one")])
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == ["seed0", "seed1"]
    config = json.loads((tmp_path / "one" / "seed1" / "config.json").read_text())
    assert config["seed"] == 1 and config["preset"]["epochs"] == 2
    main(["train", "--task", "test_point1d", "--episodes", "1", "--seeds", "0", "--logger", "none",
          "--gates", "baseline", "nskip:n=2", "--out", str(tmp_path / "two")])
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["Baseline", "NSKIP2"]
    assert (tmp_path / "two" / "NSKIP2" / "seed0" / "reward.png").exists()
    assert "NSKIP2 seed 0: best planner episode reward" in capsys.readouterr().out
    main(["train", "--task", "test_point1d", "--episodes", "2", "--seeds", "0", "--logger", "none",
          "--gates", "baseline", "spread:budget=0.4", "--out", str(tmp_path / "budget")])
    ckpt = torch.load(tmp_path / "budget" / "SPREAD@0.4" / "seed0" / "checkpoint.pt", weights_only=False)
    assert ckpt["run"]["gate"].startswith("Budget(Spread(tau=0.1") and len(ckpt["gate"]["_extra_state"]["history"]) == 1


def test_train_takes_a_refresh(tmp_path):
    main(["train", "--task", "test_point1d", "--episodes", "1", "--seeds", "0", "--logger", "none", "--gates",
          "nskip:n=2", "--refresh", "nskip:n=1", "population=5", "iterations=1", "--out", str(tmp_path)])
    ckpt = torch.load(tmp_path / "seed0" / "checkpoint.pt", weights_only=False)
    assert ckpt["run"]["refresh"] == {"gate": "NSkip(n=1)", "population": 5, "iterations": 1}
    assert "refresh_flops" in (tmp_path / "seed0" / "metrics.csv").read_text().splitlines()[0]
    with pytest.raises(SystemExit):
        main(["train", "--task", "test_point1d", "--episodes", "1", "--logger", "none", "--refresh", "nskip:n=1",
              "hidden=5", "--out", str(tmp_path / "bad")])


def test_the_example_trainer_is_the_train_command(tmp_path):
    from conftest import load_script

    load_script("examples", "train").main(["--task", "test_point1d", "--episodes", "1", "--seeds", "2",
                                           "--logger", "none", "--out", str(tmp_path)])
    config = json.loads((tmp_path / "seed2" / "config.json").read_text())
    assert config["seed"] == 2 and config["episodes"] == 1 and (tmp_path / "seed2" / "reward.png").exists()


# ----------------------------------------------------------- a gate the library has never seen
class AgeCap(ReplanGate):
    """Trusts a plan while fewer than ``cap`` of its actions were executed; counts the model updates it sees."""

    threshold_name = "cap"
    initial_threshold = 2.5
    strict = True
    updates: list[int] = []

    def __init__(self, cap: float):
        super().__init__()
        self.cap = float(cap)

    @classmethod
    def label(cls, name, params):
        return f"AGE<{params.get('cap', '?')}"

    def on_model_update(self, model, data):
        AgeCap.updates.append(data.shape[0])

    def trust(self, td, step):
        return step.float() < self.cap, step.float()


@pytest.fixture
def agecap():
    register_gate("agecap", AgeCap)
    AgeCap.updates.clear()
    yield
    GATES.pop("agecap")


def test_a_new_gate_calibrates_runs_experiment_one_and_trains_with_no_library_edit(checkpoint, tmp_path, agecap):
    main(["calibrate", "--checkpoint", checkpoint, "--gates", "agecap", "--targets", "0.5", "--episodes", "1",
          "--iterations", "3", "--check-episodes", "1", "--out", str(tmp_path / "cal")])
    (record,) = json.loads((tmp_path / "cal" / "calibration.json").read_text())
    assert record["history"][0][0] == 2.5 and record["within_5pp"]  # started from AgeCap.initial_threshold
    assert record["gate"] == f"AGE<{round(record['threshold'], 4)}"  # labelled by AgeCap.label
    assert set(AgeCap.updates) == {30}  # every gate built learnt from the planner's 30 transitions
    cap = round(record["threshold"], 4)

    main(["exp1", "--checkpoint", checkpoint, "--gates", f"agecap:cap={cap}", "--seeds", "0", "1",
          "--out", str(tmp_path / "exp1")])
    (row,) = csv.DictReader(open(tmp_path / "exp1" / "table.csv"))
    assert row["Method"] == f"AGE<{cap}" and row["seeds"] == "2" and float(row["RcPer"]) == pytest.approx(0.5)

    AgeCap.updates.clear()
    main(["train", "--task", "test_point1d", "--episodes", "2", "--seeds", "0", "--logger", "none",
          "--gates", f"agecap:cap={cap}", "--out", str(tmp_path / "train")])
    rows = list(csv.DictReader(open(tmp_path / "train" / "seed0" / "metrics.csv")))
    assert [float(r["replan_rate"]) for r in rows[1:]] == [0.5, 0.5]
    assert AgeCap.updates == [30, 60, 90]  # after every model fit, with the data so far
    assert torch.get_num_threads() == 1
