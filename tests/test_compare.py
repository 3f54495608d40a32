"""``torchrl-aui compare`` / :func:`~torchrl_aui.experiments.compare_gates`: the comparison that decides."""
from __future__ import annotations

import csv
import json
import math
import shutil
import sys
import textwrap

import pytest
from conftest import ROOT, load_script

from torchrl_aui import cli
from torchrl_aui.experiments import compare_gates
from torchrl_aui.experiments.compare import _paper_rows
from torchrl_aui.gates import GATES
from torchrl_aui.gates.calibrate import pooled_threshold
from torchrl_aui.io import FolderLock, FolderLockedError, LoadError
from torchrl_aui.viz import versus_nskip

RESULTS = ROOT / "docs" / "results"


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_compare_holds_its_folder_and_checks_its_logs(checkpoint, tmp_path):
    kwargs = {"out": tmp_path, "seeds": [0], "nskip": [1]}
    with FolderLock(tmp_path, "another run"), pytest.raises(FolderLockedError, match="another run"):
        compare_gates(checkpoint, **kwargs)
    (tmp_path / "episodes.jsonl").write_text('{"spec": "baseline", "seed": "zero"}\n')
    with pytest.raises(LoadError, match=r"episodes.jsonl, line 1"):
        compare_gates(checkpoint, **kwargs)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"gates": ["nosuch"]}, KeyError, "unknown gate 'nosuch'"),
    ({"gates": ["spread:tau=0.1"]}, ValueError, "sets 'tau', the threshold that calibration chooses"),
    ({"gates": ["nskip"], "targets": [0.0]}, ValueError, r"a rate must be a number in \(0, 1\]"),
    ({"targets": 0.2}, TypeError, "non-empty list of rates"),
    ({"seeds": 3}, TypeError, "not a count"),
    ({"nskip": [0]}, ValueError, "integer >= 1"),
    ({"gates": ["cb"], "grid_gates": ["fsa"], "grid": [1.0]}, ValueError, "not among the gates"),
    ({"gates": ["cb"], "grid_gates": ["cb"]}, ValueError, "grid_gates need grid"),
    ({"fixed": ["fut:betta=3"]}, TypeError, "betta"),
])
def test_compare_refuses_bad_arguments_before_running_anything(checkpoint, tmp_path, kwargs, error, match):
    with pytest.raises(error, match=match):
        compare_gates(checkpoint, **{"out": tmp_path / "out", **kwargs})
    assert not (tmp_path / "out" / "episodes.jsonl").exists()


def test_compare_calibrates_pairs_and_resumes(checkpoint, tmp_path, capsys):
    guesses = tmp_path / "beta_for_rate.csv"
    guesses.write_text("reading,beta_0.3,beta_0.1\ngap:lookahead=8,0.25,nan\n")
    out = tmp_path / "out"
    args = ["compare", "--checkpoint", checkpoint, "--seeds", "0", "1", "--out", str(out), "--gates",
            "gap:lookahead=8", "fsa", "--targets", "0.3", "--nskip", "1", "2", "3", "--fixed", "fut:beta=2,lookahead=1",
            "--calibration-episodes", "1", "--calibration-iterations", "2", "--initial-from", str(guesses),
            "--csv", str(tmp_path / "copy.csv"), "--phase-split", "10"]
    cli.main(args)
    assert "| baseline |" in capsys.readouterr().out
    assert (tmp_path / "copy.csv").read_bytes() == (out / "table.csv").read_bytes()
    calibration = _lines(out / "calibration.jsonl")
    gap = next(c for c in calibration if c["family"] == "gap:lookahead=8")
    assert gap["initial"] == 0.25 and gap["history"][0][0] == 0.25
    fsa = next(c for c in calibration if c["family"] == "fsa")
    assert fsa["history"][0][0] == GATES["fsa"].initial_threshold  # no --initial: the gate's own start
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert [r["method"] for r in rows] == ["baseline", "fsa", "gap:lookahead=8", "fut:beta=2,lookahead=1 (fixed)"]
    assert rows[0]["diff_mean"] == "0.0" and rows[0]["replan_rate"] == "1.0"
    assert rows[0]["wins"] == "0/2" and rows[0]["early_rate"] == rows[0]["late_rate"] == "1.0"
    episodes = _lines(out / "episodes.jsonl")
    assert len(episodes) == 2 * 7 and {e["seed"] for e in episodes} == {0, 1}
    gap_eps = [e for e in episodes if e["spec"].startswith("gap")]
    assert float(rows[2]["replan_rate"]) == pytest.approx(sum(e["replans"] / e["steps"] for e in gap_eps) / 2)
    assert (out / "reward_vs_rate.png").stat().st_size > 0
    assert json.loads((out / "config.json").read_text())["task"] == "test_point1d"
    (stack,) = _lines(out / "provenance.jsonl")
    assert stack["jobs"] == 2 + 14 and stack["packages"]["torch"]
    cli.main(args)  # resumes: nothing is rerun
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 14
    assert len(_lines(out / "provenance.jsonl")) == 1
    assert len((out / "calibration.jsonl").read_text().splitlines()) == 2
    with pytest.raises(SystemExit):
        cli.main([*args, "--set", "population=12", "elites=3"])
    assert "holds a comparison of" in capsys.readouterr().err


def test_compare_grid_chooses_each_target_by_a_monotone_fit(checkpoint, tmp_path):
    kwargs = {"out": tmp_path, "seeds": [0], "grid": [0.1, 1, 10], "targets": [0.5, 0.25], "nskip": [1],
              "calibration_episodes": 1}
    result = compare_gates(checkpoint, ["cb"], **kwargs)
    points = [tuple(g["history"][0]) for g in _lines(tmp_path / "grid.jsonl")]
    assert sorted(t for t, _ in points) == [0.1, 1.0, 10.0]
    calibration = _lines(tmp_path / "calibration.jsonl")
    assert [c["target"] for c in calibration] == [0.5, 0.25]
    for c in calibration:
        assert (c["threshold"], c["calibration_rate"]) == pooled_threshold(sorted(points), c["target"])
        assert c["rule"] == "grid, pooled_threshold" and c["spec"] == f"cb:c={c['threshold']}"
    assert [c["spec"] for c in result.calibrations] == [c["spec"] for c in calibration]
    compare_gates(checkpoint, ["cb"], **kwargs)  # resumes: no grid point and no calibration is repeated
    assert len((tmp_path / "grid.jsonl").read_text().splitlines()) == 3
    assert len((tmp_path / "calibration.jsonl").read_text().splitlines()) == 2


def test_compare_grid_gates_grids_some_families_and_searches_the_others(checkpoint, tmp_path):
    compare_gates(checkpoint, ["cb", "fut:lookahead=1"], out=tmp_path, seeds=[0], grid=[0.1, 10],
                  grid_gates=["cb"], targets=[0.5], nskip=[1], calibration_episodes=1, calibration_iterations=1,
                  initial=2.0)
    assert {g["family"] for g in _lines(tmp_path / "grid.jsonl")} == {"cb"}  # FUT's β never tried at CB's values
    calibration = {c["family"]: c for c in _lines(tmp_path / "calibration.jsonl")}
    assert calibration["cb"]["rule"] == "grid, pooled_threshold"
    assert "rule" not in calibration["fut:lookahead=1"] and calibration["fut:lookahead=1"]["initial"] == 2.0


def test_compare_remakes_the_committed_spread_cartpole_table_from_its_episodes(tmp_path):
    """The committed Spread table (docs/results/gates_spread_cartpole), from the committed logs, without the model."""
    spread = RESULTS / "gates_spread_cartpole"
    with open(tmp_path / "episodes.jsonl", "w") as f:  # N-Skip and PETS come from the first comparison's folder
        f.write((RESULTS / "gates_vs_nskip_cartpole" / "episodes.jsonl").read_text())
        f.write((spread / "episodes.jsonl").read_text())
    for name in ("grid.jsonl", "calibration.jsonl", "config.json"):
        shutil.copy(spread / name, tmp_path / name)
    result = compare_gates("runs/exp1_model/h200/checkpoint_ep25.pt", ["spread"], out=tmp_path,
                           planner={"population": 200, "elites": 20, "iterations": 5, "particles": 10},
                           grid=[0.03, 0.04, 0.05, 0.065, 0.08, 0.1, 0.13, 0.16, 0.2, 0.25, 0.32, 0.4],
                           seeds=range(10), phase_split=30)
    assert (tmp_path / "table.md").read_text() == (spread / "table.md").read_text()
    assert not (tmp_path / "provenance.jsonl").exists()  # nothing ran
    committed = list(csv.DictReader(open(RESULTS / "gates_spread_cartpole.csv")))
    assert len(result.rows) == len(committed) == 6
    for new, old in zip(result.rows, committed):
        for column, value in old.items():
            try:
                assert float(new[column]) == pytest.approx(float(value), rel=1e-12, abs=1e-12), column
            except ValueError:
                assert str(new[column]) == value, column
    assert result.row("SPREAD0.065")["diff_mean"] == pytest.approx(3.42183, abs=1e-5)


def test_a_gate_in_a_file_outside_the_package_is_compared_through_the_command_line(checkpoint, tmp_path, capsys,
                                                                                    monkeypatch):
    (tmp_path / "my_outside_gate.py").write_text(textwrap.dedent('''
        import torch
        from torchrl_aui.gates import ReplanGate, register_gate

        class PlanAge(ReplanGate):
            """Keeps a plan younger than ``age`` steps: a schedule written as a thresholded gate."""

            threshold_name = "age"
            initial_threshold = 2.0

            def __init__(self, age: float = 2.0):
                super().__init__()
                self.age = float(age)

            def trust(self, td, step):
                score = step.to(torch.float32)
                return score < self.age, score

        register_gate("planage", PlanAge)
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    saved = dict(GATES)
    try:
        cli.main(["compare", "--import", "my_outside_gate", "--checkpoint", checkpoint, "--gates", "planage",
                  "--targets", "0.5", "--nskip", "1", "2", "--seeds", "0", "1", "--calibration-episodes", "1",
                  "--calibration-iterations", "3", "--out", str(tmp_path / "out")])
    finally:
        GATES.clear()
        GATES.update(saved)
        sys.modules.pop("my_outside_gate", None)
    table = capsys.readouterr().out
    assert "| planage | 0.500 |" in table
    rows = list(csv.DictReader(open(tmp_path / "out" / "table.csv")))
    assert [r["method"] for r in rows] == ["baseline", "planage"]
    assert not math.isnan(float(rows[1]["diff_mean"]))  # at a rate inside N-Skip's curve


def test_the_benchmark_script_is_the_command_with_its_searches_starting_at_1(checkpoint, tmp_path, capsys):
    bench = load_script("benchmarks", "gates_vs_nskip")
    args = bench.build_parser().parse_args(["--checkpoint", checkpoint])
    assert args.initial == 1.0 and args.out == "runs/gates_vs_nskip"
    assert cli.build_parser().parse_args(["compare", "--checkpoint", checkpoint]).initial is None
    with pytest.raises(SystemExit):
        bench.main(["--checkpoint", checkpoint, "--out", str(tmp_path), "--set", "hidden=3"])
    assert "unknown field 'hidden'" in capsys.readouterr().err


def test_the_difference_panel_draws_each_comparable_row_with_its_interval():
    from matplotlib.figure import Figure

    nan = float("nan")
    rows = [{"method": "baseline", "replan_rate": 1.0, "diff_mean": 0.0, "diff_ci_low": 0.0, "diff_ci_high": 0.0},
            {"method": "fsa", "replan_rate": 0.3, "diff_mean": 2.0, "diff_ci_low": 1.0, "diff_ci_high": 4.0},
            {"method": "fsa", "replan_rate": 0.1, "diff_mean": -8.0, "diff_ci_low": -20.0, "diff_ci_high": 1.0},
            {"method": "fsa", "replan_rate": 0.02, "diff_mean": nan, "diff_ci_low": nan, "diff_ci_high": nan},
            {"method": "cb:c=1 (fixed)", "replan_rate": 0.01, "diff_mean": nan, "diff_ci_low": nan,
             "diff_ci_high": nan}]
    families = versus_nskip._families(rows)
    assert list(families) == ["fsa", "cb:c=1 (fixed)"]
    assert [r["replan_rate"] for r in families["fsa"]] == [0.02, 0.1, 0.3]
    ax = Figure().subplots()
    versus_nskip._draw_differences(ax, families, {"fsa": "C0", "cb:c=1 (fixed)": "C1"})
    (bars,) = ax.containers  # the row outside N-Skip's rates and the all-NaN family are left out
    x, y = bars.lines[0].get_data()
    assert list(x) == [10.0, 30.0] and list(y) == [-8.0, 2.0]
    segments = bars.lines[2][0].get_segments()
    assert [(seg[0][1], seg[1][1]) for seg in segments] == [(-20.0, 1.0), (1.0, 4.0)]
    assert ax.get_yscale() == "symlog"


def test_the_figure_draws_the_papers_rows_of_each_family_we_ran():
    from torchrl_aui.experiments import PAPER

    rows = [{"method": m} for m in ("baseline", "fut:lookahead=1,scale=model", "fut:beta=4,lookahead=1 (fixed)",
                                    "bicho:lookahead=10", "fsa:max_age=15", "gap:lookahead=25")]
    drawn = _paper_rows(rows, PAPER["pets_pusher"])
    assert set(drawn) == {("FUT01", "fut:lookahead=1,scale=model"), ("BICHO10", "bicho:lookahead=10"),
                          ("FSA", "fsa:max_age=15")}  # a family drawn once, in its first colour; the paper has no GAP
    bicho = sorted((v[3], v[0]) for k, v in PAPER["pets_pusher"].items() if k.startswith("BICHO10β"))
    assert sorted(drawn["BICHO10", "bicho:lookahead=10"]) == bicho and len(bicho) == 5
    assert len(drawn["FSA", "fsa:max_age=15"]) == 2  # FSA0.50 and FSA0.90
    assert set(_paper_rows(rows[:2], PAPER["pets_cartpole"])) == {("FUT01", "fut:lookahead=1,scale=model")}
    ax = _axes()
    versus_nskip._draw_rewards(ax, {"bicho:lookahead=10": []}, {"bicho:lookahead=10": "C0"}, [],
                               [(0.5, 10.0)], {("BICHO10", "bicho:lookahead=10"): bicho},
                               [("BICHO10β8 (paper)", 0.4, 1.0)])
    assert [ln.get_label() for ln in ax.lines if not ln.get_label().startswith("_")] == ["N-Skip (paper)", "BICHO10 (paper)"]
    assert [t.get_text() for t in ax.texts] == ["BICHO10β8 (paper)"]


@pytest.mark.parametrize("paper_reward, twin", [(400.0, False), (4000.0, True)])
def test_the_papers_rewards_get_their_own_axis_when_far_larger_than_ours(paper_reward, twin):
    ax = _axes()
    rows = {"fut:lookahead=1": [{"replan_rate": 0.5, "reward_mean": 600.0, "reward_std": 10.0}]}
    pax = versus_nskip._draw_rewards(ax, rows, {"fut:lookahead=1": "C0"}, [(1.0, 800.0, 5.0), (0.5, 650.0, 5.0)],
                                     [(1.0, 5 * paper_reward), (0.5, paper_reward)], {})
    assert (pax is not ax) == twin
    assert [ln.get_label() for ln in pax.lines][-1] == "N-Skip (paper)"
    assert "N-Skip (ours)" in [ln.get_label() for ln in ax.lines]
    if twin:  # 20000 against our 800: each on its own scale
        assert pax.get_ylim()[1] > 10000 > ax.get_ylim()[1]


def _axes():
    from matplotlib.figure import Figure

    return Figure().subplots()
