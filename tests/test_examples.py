"""The example scripts run end to end on the tiny task (CleanRL-style smoke tests)."""
import json
import math
import shutil
from pathlib import Path

import pytest
from conftest import load_script


@pytest.fixture(autouse=True)
def _examples_on_path(examples):
    pass


def load_example(name):
    return load_script("examples", name)


def test_exp1_sweep_tables_and_resume(checkpoint, tmp_path):
    exp1 = load_example("exp1")
    args = ["--checkpoint", checkpoint, "--seeds", "0", "1", "--out", str(tmp_path),
            "--gates", "baseline", "nskip:n=2", "fut:beta=1,lookahead=2", "fsa:c=0.9"]
    exp1.main(args)
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted((r["label"], r["seed"]) for r in records) == sorted(
        (label, seed) for label in ("Baseline", "NSKIP2", "FUT02β1", "FSA0.90") for seed in (0, 1))
    assert all(len(r["replanned"]) == r["steps"] and r["replanned"].count("1") == r["replans"] for r in records)
    by_label = {r["label"]: r for r in records}
    assert by_label["Baseline"]["replans"] == 30 and by_label["NSKIP2"]["replanned"] == "100" * 10
    assert 1 <= by_label["FUT02β1"]["replans"] <= 30 and by_label["FUT02β1"]["gate_model_rows"] > 0
    table = (tmp_path / "table.md").read_text().splitlines()
    assert len(table) == 2 + 4 and table[2].startswith("| Baseline | 2 | ")
    assert (tmp_path / "reward_vs_replanning.png").stat().st_size > 0
    assert (tmp_path / "trajectory_quality.png").stat().st_size > 0
    assert (tmp_path / "gate_scores.png").stat().st_size > 0
    fut = next(r for r in records if r["label"] == "FUT02β1")
    assert all(c == "1" for c, s in zip(fut["replanned"], fut["score"]) if s is None)  # no score: forced replan
    assert sum(s is not None for s in fut["score"]) >= 15

    exp1.main(args)  # everything is done: nothing is rerun
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 8
    with pytest.raises(ValueError, match="another planner config"):
        exp1.main([*args, "--set", "population=12", "elites=3"])
    with pytest.raises(ValueError, match="--set: unknown field 'hidden'"):
        exp1.main([*args, "--set", "hidden=3"])
    with pytest.raises(ValueError, match="no default sweep"):
        exp1.main(["--checkpoint", checkpoint, "--out", str(tmp_path / "default")])


def test_paper_tables_use_our_labels():
    from torchrl_aui.experiments import PAPER, SWEEPS
    from torchrl_aui.gates.registry import gate_label, make_gate

    for task, sweep in SWEEPS.items():
        labels = [gate_label(s) for s in sweep]
        assert len(set(labels)) == len(labels)
        for s in sweep:
            make_gate(s)
        matched = set(labels) & set(PAPER[task])
        assert {"Baseline", "NSKIP1", "NSKIP3"} <= matched, task


def test_calibrate_nskip_and_resume(checkpoint, tmp_path):
    calibrate = load_example("calibrate")
    args = ["--checkpoint", checkpoint, "--gates", "nskip", "--targets", "0.5", "--episodes", "1",
            "--iterations", "3", "--check-episodes", "2", "--out", str(tmp_path)]
    calibrate.main(args)
    (row,) = json.loads((tmp_path / "calibration.json").read_text())
    assert row["threshold"] == 1 and row["check_rates"] == [0.5, 0.5] and row["within_5pp"]
    assert "| NSKIP1 | 0.50 | 1 | 1 / 2 | 0.500 | 0.500 | 0.000 | 0.50-0.50 | yes |" in (tmp_path / "calibration.md").read_text()
    calibrate.main(args)
    assert len((tmp_path / "calibration.jsonl").read_text().splitlines()) == 1


def test_fut_kl_terms_covers_every_plan_age(checkpoint, capsys):
    bench = _load_benchmark("fut_kl_terms")
    bench.main(["--checkpoint", checkpoint, "--seeds", "0"])
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert [int(r[0]) for r in rows] == list(range(1, 8))  # plan horizon 8: ages 1..7
    for _, steps, var_term, mean_term, kl, _ in rows:
        (v, mv), (m, mm), (k, _) = (map(float, c.replace("(", " ").replace(")", " ").split())
                                    for c in (var_term, mean_term, kl))
        assert int(steps) >= 1 and min(v, mv, m, mm) >= 0  # log x + 1/x - 1 >= 0
        assert abs(v + m - k) <= 0.011


def test_spread_scale_reads_the_fresh_plans_spread_of_each_checkpoint(checkpoint, capsys):
    from torchrl_aui.training import load_pretrained

    bench = load_script("benchmarks", "spread_scale")
    bench.main(["--checkpoints", checkpoint, checkpoint, "--seeds", "0", "1", "--steps", "6",
                "--taus", "0", "1e9"])
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert len(rows) == 2 and rows[0] == rows[1]  # seeded: the same checkpoint reads the same
    path, n, median, q10, q90, fail_0, fail_big = (c.strip() for c in rows[0])
    assert path == checkpoint and int(n) == load_pretrained(checkpoint)[3].shape[0]
    assert 0 < float(q10) <= float(median) <= float(q90)
    assert (fail_0, fail_big) == ("100%", "0%")
    n, scores = bench.fresh_plan_spread(checkpoint, [0, 1], 6)
    assert scores.shape == (10,) and scores.isfinite().all()  # 5 scored steps per episode
    with pytest.raises(SystemExit):
        bench.main(["--checkpoints", checkpoint, "--steps", "1"])


def _load_benchmark(name):
    return load_script("benchmarks", name)


def test_gate_readings_scores_every_reading_on_the_same_plans(checkpoint, tmp_path):
    import csv

    bench = _load_benchmark("gate_readings")
    readings = ["fut:lookahead=1", "fut:lookahead=1,scale=model", "gap:lookahead=8,reference=planned_state"]
    bench.main(["--checkpoint", checkpoint, "--control", "nskip:n=3", "--gates", *readings, "--seeds", "200",
                "--paper", "fut:lookahead=1=0.5,5", "--out", str(tmp_path)])
    rows = list(csv.DictReader(open(tmp_path / "readings.csv")))
    assert {r["reading"] for r in rows} == set(readings)
    assert {int(r["age"]) for r in rows} == {1, 2, 3, 4}  # N-Skip(3) judges ages 1..4 (4 replans)
    n = {(r["reading"], r["age"]) : int(r["n"]) for r in rows}
    assert len({n[(r, "1")] for r in readings}) == 1  # every reading scored the same rows
    betas = list(csv.DictReader(open(tmp_path / "beta_for_rate.csv")))
    assert [b["reading"] for b in betas] == readings
    assert "estimated rates of fut:lookahead=1" in (tmp_path / "beta_for_rate.md").read_text()


def test_rate_estimate_from_plan_scores():
    bench = _load_benchmark("gate_readings")
    plans = [[{"r": 0.1}, {"r": 0.5}, {"r": 2.0}], [{"r": 3.0}, {"r": 3.0}, {"r": 3.0}]]
    # beta 1: the first plan is kept for 2 steps and judged out at age 3, the second at age 1
    assert bench.rate_at(plans, "r", 1.0, cap=4) == 2 / (3 + 1)
    assert bench.rate_at(plans, "r", 10.0, cap=4) == 2 / 8  # never reached: the controller's cap
    assert bench.rate_at(bench.plans_from_log([(1, {"r": 0}), (2, {"r": 0}), (1, {"r": 0})]), "r", 1, 3) == 2 / 6
    beta = bench.beta_for_rate(plans, "r", 2 / (3 + 1), cap=4)
    assert 0.5 < beta <= 2.0


def test_benchmark_sets_are_checked_before_any_work(capsys):
    tasks = _load_benchmark("tasks")
    assert tasks._parse_overrides(["pets_reacher:epochs=10", "pets_halfcheetah:task_horizon=300,population=50",
                                   "pets_reacher:weight_decays=0,0,0"]) == {
        "pets_reacher": {"epochs": 10, "weight_decays": (0, 0, 0)},
        "pets_halfcheetah": {"task_horizon": 300, "population": 50}}
    with pytest.raises(ValueError, match="TASK:FIELD=VALUE"):
        tasks._parse_overrides(["epochs=10"])
    with pytest.raises(SystemExit):
        tasks.main(["--tasks", "pets_reacher", "--set", "pets_reacher:hiden=3"])
    assert "--set pets_reacher: unknown field 'hiden'" in capsys.readouterr().err
    for name, extra in (("gates_vs_nskip", []), ("gate_readings", ["--gates", "fsa"]), ("fut_kl_terms", [])):
        with pytest.raises(SystemExit):
            _load_benchmark(name).main(["--checkpoint", "no_such_checkpoint.pt", *extra, "--set", "hidden=3"])
        assert "unknown field 'hidden'" in capsys.readouterr().err, name


def test_sweep_scaling_compares_worker_counts_on_the_same_rewards(checkpoint, capsys):
    results = _load_benchmark("sweep_scaling").main(
        ["--checkpoint", checkpoint, "--gates", "baseline", "nskip:n=2", "--seeds", "0", "--workers", "1", "2",
         "--import", "conftest"])  # spawned workers learn the tiny task from conftest
    assert [(r["workers"], r["episodes"]) for r in results] == [(1, 2), (2, 2)]
    assert results[0]["speedup"] == 1.0 and results[1]["wall_s"] > 0
    assert "same per-episode rewards for every worker count" in capsys.readouterr().out


def test_compute_frontier_writes_one_row_per_planner_and_gate(checkpoint, tmp_path, capsys):
    import csv

    bench = _load_benchmark("compute_frontier")
    assert bench.PLANNERS["icem"]["planner"] == "icem" and bench.PLANNERS["cem"]["population"] == 200
    out, table, figure = tmp_path / "runs", tmp_path / "frontier.csv", tmp_path / "frontier.png"
    args = ["--checkpoint", checkpoint, "--seeds", "0", "--gates", "baseline", "nskip:n=2", "--out", str(out),
            "--csv", str(table), "--figure", str(figure), "--task", "point1d",
            "--set", "population=8", "elites=2", "iterations=2", "particles=2"]
    rows = bench.main(args)
    with open(table) as f:
        read = list(csv.DictReader(f))
    assert tuple(read[0]) == bench.COLUMNS
    assert [(r["planner"], r["gate"]) for r in read] == [(p, g) for p in ("cem", "icem") for g in ("baseline", "nskip:n=2")]
    assert float(read[0]["flops_ratio_vs_pets_cem"]) == 1.0 and float(read[0]["replan_rate"]) == 1.0
    assert 0.3 < float(read[1]["replan_rate"]) < 0.4 and float(read[1]["flops_ratio_vs_pets_cem"]) < 1.0
    assert all(r["task"] == "point1d" and r["seeds"] == "1" for r in read) and figure.stat().st_size > 0
    assert "goal " in capsys.readouterr().out
    assert bench.main(args) == rows  # resumed from the logs: nothing run again
    bench.main([a if a != "point1d" else "other" for a in args])  # another task's rows join the same CSV
    with open(table) as f:
        assert [r["task"] for r in csv.DictReader(f)] == ["point1d"] * 4 + ["other"] * 4


def test_compute_frontier_reads_negative_rewards_as_costs():
    bench = _load_benchmark("compute_frontier")

    def row(planner, gate, reward, ratio):
        return {"planner": planner, "gate": gate, "reward_mean": reward, "flops_per_episode": ratio * 1e12,
                "flops_ratio_vs_pets_cem": ratio}

    rows = [row("cem", "baseline", -50.0, 1.0), row("icem", "nskip:n=3", -50.9, 0.06),
            row("icem", "nskip:n=5", -51.5, 0.04)]
    best = bench.best_points(rows)  # -50.9 is a cost 1.018 times PETS-CEM's (within 1/0.98), -51.5 is 1.03
    assert best["met"] and best["best_within_flops"]["gate"] == "nskip:n=3"
    assert best["cheapest_at_reward"]["gate"] == "nskip:n=3"
    rows[1]["reward_mean"] = -52.0
    assert not bench.best_points(rows)["met"]


def _run_shell_benchmark(name, *args, cwd):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / name
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    return subprocess.run(["bash", str(script), *args], check=True, cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def test_gpu_script_runs_on_cpu_and_writes_one_json(tmp_path):
    out = tmp_path / "gpu.json"
    _run_shell_benchmark("gpu.sh", "--device", "cpu", "--smoke", "--out", str(out), cwd=tmp_path)
    result = json.loads(out.read_text())
    assert result["info"]["device"] == "cpu" and [r["preset"] for r in result["results"]] == ["cpu"]
    assert result["results"][0]["median_wall"]["ours"] > 0
    episode = result["gated_episode"]
    assert episode["device"] == "cpu" and episode["steps"] == 200 and 0 < episode["replan_rate"] < 1
    assert episode["plan_flops"] > 0
    exp1 = result["exp1_episode"]
    assert exp1["device"] == "cpu" and exp1["spec"] == "fut:beta=4,lookahead=1" and 0 < exp1["replans"] <= 200


def test_halfcheetah_gpu_script_runs_its_experiment_on_cpu(tmp_path):
    import csv

    out = tmp_path / "exp2_hc"
    _run_shell_benchmark("exp2_halfcheetah_gpu.sh", "--device", "cpu", "--smoke", "--out", str(out), cwd=tmp_path)
    with open(out / "report" / "table.csv") as f:
        rows = {r["Method"]: r for r in csv.DictReader(f)}
    assert list(rows) == ["Baseline", "FUT01β0.1", "BICHO10β0.05"]
    assert float(rows["FUT01β0.1"]["paper Rw"]) == 12605.52  # the paper's online HalfCheetah row
    metrics = out / "Baseline" / "seed0" / "metrics.csv"
    assert len(metrics.read_text().splitlines()) == 1 + 2  # the random episode and one planner episode


def test_budget_online_compares_budgets_with_nskip_and_pets(tmp_path, capsys):
    import csv

    from torchrl_aui.analysis import relative_reward
    from torchrl_aui.experiments import run_exp2

    gates = ["baseline", "nskip:n=2", "spread:budget=0.34,budget_min_scores=3"]
    run_exp2("test_point1d", gates, [0, 1], episodes=4, out=tmp_path / "runs")
    bench = _load_benchmark("budget_online")
    path = tmp_path / "budget_online.csv"
    path.write_text("task,method\nother_task,KEPT\ntest_point1d,OLD\nlast_task,LAST\n")
    rows = bench.main(["--runs", str(tmp_path / "runs"), "--task", "test_point1d", "--out", str(tmp_path / "out"),
                       "--csv", str(path), "--burn-in", "1", "--split", "10", "--keep-runs"])
    by = {r["method"]: r for r in rows}
    assert set(by) == {"Baseline", "NSKIP2", "SPREAD@0.34,min_scores=3"}
    assert by["Baseline"]["reward_ratio"] == 1.0 and by["Baseline"]["flops_ratio"] == 1.0
    assert by["NSKIP2"]["replan_rate"] == pytest.approx(1 / 3) and by["NSKIP2"]["rate_err_max"] < 0.04
    budget = by["SPREAD@0.34,min_scores=3"]
    assert budget["target_rate"] == 0.34 and 0 <= budget["rate_err_max"] <= 0.66
    assert budget["diff_ci_low"] <= budget["diff_vs_nskip"] <= budget["diff_ci_high"]  # paired with NSKIP2
    assert 0 <= budget["early_rate"] <= 1 and 0 <= budget["late_rate"] <= 1
    nskip = by["NSKIP2"]
    assert nskip["headroom_ci_low"] <= nskip["headroom"] <= nskip["headroom_ci_high"]
    assert budget["headroom"] == "" and by["Baseline"]["headroom"] == ""
    written = list(csv.DictReader(open(path)))
    assert [r["method"] for r in written] == ["KEPT", "Baseline", "NSKIP2", "SPREAD@0.34,min_scores=3", "LAST"]
    assert list(written[1]) == list(bench.COLUMNS)
    assert (tmp_path / "out" / "budget_online.png").stat().st_size > 0
    assert json.loads((tmp_path / "out" / "provenance.json").read_text())["packages"]["torch"]
    kept = tmp_path / "out" / "runs" / "NSKIP2" / "seed1"
    assert (kept / "metrics.csv").exists() and (kept / "decisions.jsonl").exists()
    printed = capsys.readouterr().out
    assert "| SPREAD@0.34,min_scores=3 | 0.34 | 2 |" in printed
    assert f"| NSKIP2 | 0.333333 | {nskip['headroom']:+.2f} [" in printed
    # reported at fewer episodes than the runs have: the kept copies stop there and report the same
    short = bench.main(["--runs", str(tmp_path / "runs"), "--task", "test_point1d", "--out", str(tmp_path / "out3"),
                        "--burn-in", "1", "--split", "10", "--keep-runs", "--episodes", "3"])
    kept = tmp_path / "out3" / "runs" / "NSKIP2" / "seed1"
    assert [r["iteration"] for r in csv.DictReader(open(kept / "metrics.csv"))] == ["0", "1", "2", "3"]
    decisions = (kept / "decisions.jsonl").read_text().splitlines()
    assert [json.loads(line)["iteration"] for line in decisions] == [0, 1, 2, 3]
    again = bench.main(["--runs", str(tmp_path / "out3" / "runs"), "--task", "test_point1d",
                        "--out", str(tmp_path / "out4"), "--burn-in", "1", "--split", "10"])
    assert again == short
    methods = bench.read_methods([tmp_path / "runs"])
    del methods["Baseline"][1]  # a seed PETS did not run: still paired with N-Skip, left out of the PETS ratios
    label = "SPREAD@0.34,min_scores=3"
    alone = bench.row_of("t", label, methods[label], methods, 4, 1, 10)
    assert alone["seeds"] == 2 and alone["diff_vs_nskip"] == budget["diff_vs_nskip"]
    best = lambda run: max(r["episode_reward"] for r in run["rows"][1:])  # noqa: E731
    assert alone["rate_err_max"] == budget["rate_err_max"]
    ratio = relative_reward(best(methods[label][0]), best(methods["Baseline"][0]))
    assert alone["reward_ratio"] == pytest.approx(ratio)
    held_out = tmp_path / "held_out"  # seeds that only N-Skip and the budget ran: no PETS columns
    for name in ("NSKIP2", label):
        shutil.copytree(tmp_path / "runs" / name, held_out / name)
    with pytest.raises(SystemExit, match="--episodes"):
        bench.main(["--runs", str(held_out), "--task", "t", "--out", str(tmp_path / "held_out_report")])
    alone = {r["method"]: r for r in bench.main(["--runs", str(held_out), "--task", "t", "--episodes", "4",
                                                   "--out", str(tmp_path / "held_out_report"), "--burn-in", "1",
                                                   "--split", "10"])}
    gated = alone[label]
    assert gated["diff_vs_nskip"] == budget["diff_vs_nskip"] and gated["rate_err_max"] == budget["rate_err_max"]
    assert gated["reward_ratio"] == gated["flops_ratio"] == alone["NSKIP2"]["headroom"] == ""
    assert gated["best_reward"] == pytest.approx((best(methods[label][0]) + best(methods[label][1])) / 2)
    more = tmp_path / "more"  # seeds run later elsewhere join the method; of a seed in both, the longest run counts
    for label, seed in (("NSKIP2", "seed1"), ("NSKIP2", "seed0"), ("Baseline", "seed1"), ("Baseline", "seed0")):
        shutil.copytree(tmp_path / "runs" / label / seed, more / label / ("seed7" if seed == "seed1" else seed))
    cut = tmp_path / "runs" / "Baseline" / "seed0" / "metrics.csv"
    cut.write_text("".join(cut.read_text().splitlines(keepends=True)[:-1]))  # an unfinished run
    merged = bench.read_methods([tmp_path / "runs", more])
    assert sorted(merged["NSKIP2"]) == [0, 1, 7] and sorted(merged["Baseline"]) == [0, 1, 7]
    assert merged["NSKIP2"][0]["path"] == tmp_path / "runs" / "NSKIP2" / "seed0"
    assert merged["Baseline"][0]["path"] == more / "Baseline" / "seed0"
    rewards = lambda run: [r["episode_reward"] for r in run["rows"]]  # noqa: E731
    assert rewards(merged["NSKIP2"][7]) == rewards(merged["NSKIP2"][1])
    rates = _load_benchmark("budget_rates")
    runs = str(tmp_path / "runs")
    figure = rates.main(["--out", str(tmp_path / "rates.png"), "--panel", "tiny", f"{runs}:SPREAD@0.34,min_scores=3",
                         f"{runs}:NSKIP2"])
    assert figure.stat().st_size > 0 and rates.rates(tmp_path / "runs", "NSKIP2").shape == (2, 4)
    with pytest.raises(SystemExit, match="is not FOLDER:LABEL"):
        rates.main(["--out", str(tmp_path / "x.png"), "--panel", "tiny", "NSKIP2"])


def _halfcheetah_run(folder, seed, rewards):
    """``folder/seed<seed>/metrics.csv`` of a run with these episode rewards, one hour per episode."""
    import csv

    (folder / f"seed{seed}").mkdir(parents=True)
    with open(folder / f"seed{seed}" / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["iteration", "episode_reward", "replan_rate", "plan_flops",
                                               "plan_time", "train_time", "episode_time", "wall_time", "steps",
                                               "replans", "gate_time", "iteration_time"])
        writer.writeheader()
        for i, reward in enumerate(rewards):
            writer.writerow({"iteration": i, "episode_reward": reward, "replan_rate": 0.5 if i else 0.0,
                             "plan_flops": 1e9 * i, "plan_time": 10.0 * i, "train_time": 1.0,
                             "episode_time": 11.0, "wall_time": 3600.0 * (i + 1), "steps": 1000,
                             "replans": 500 if i else 0, "gate_time": 0.0, "iteration_time": 12.0})


def test_halfcheetah_report_reads_each_seeds_metrics_as_far_as_it_got(tmp_path, capsys):
    import csv

    bench = _load_benchmark("halfcheetah")
    for seed, rewards in ((0, [-300.0, -80.0, 120.0]), (1, [-250.0])):
        _halfcheetah_run(tmp_path, seed, rewards)
    table = bench.main(["--runs", str(tmp_path), "--out", str(tmp_path / "report")])
    assert "| 0 | 2 | 120.0 | 2 | 0.500 | 3.00 |" in table
    assert "| 1 | 0 |  |  |  | 1.00 |" in table
    rows = list(csv.DictReader(open(tmp_path / "report" / "learning.csv")))
    assert [(r["seed"], r["iteration"]) for r in rows] == [("0", "0"), ("0", "1"), ("0", "2"), ("1", "0")]
    assert (tmp_path / "report" / "learning.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="train first"):
        bench.main(["--runs", str(tmp_path / "none")])


def test_halfcheetah_report_keeps_the_seeds_of_an_earlier_learning_csv_whose_runs_are_gone(tmp_path):
    bench = _load_benchmark("halfcheetah")
    run = _halfcheetah_run
    run(tmp_path / "before", 0, [-269.0289306640625, -94.66943359375])
    run(tmp_path / "before", 2, [-1.0])
    bench.main(["--runs", str(tmp_path / "before"), "--out", str(tmp_path / "old")])
    run(tmp_path / "now", 1, [-486.5, -25.5, 40.0])
    run(tmp_path / "now", 2, [-2.0, 3.0])
    table = bench.main(["--runs", str(tmp_path / "now"), "--out", str(tmp_path / "new"),
                        "--keep", str(tmp_path / "old" / "learning.csv")])
    old = (tmp_path / "old" / "learning.csv").read_text().splitlines()
    new = (tmp_path / "new" / "learning.csv").read_text().splitlines()
    assert new[:3] == old[:3]  # the header and seed 0's rows, to the digit
    assert [line.split(",")[:2] for line in new[3:]] == [["1", "0"], ["1", "1"], ["1", "2"], ["2", "0"], ["2", "1"]]
    assert [line.split("|")[1].strip() for line in table.splitlines()[2:]] == ["0", "1", "2"]
    assert "| 2 | 1 | 3.0 |" in table  # a seed under --runs replaces the kept one


def test_halfcheetah_report_counts_the_steps_on_its_back_from_the_checkpoints_buffer(tmp_path):
    import csv
    import math

    import torch
    from tensordict import TensorDict

    from torchrl_aui.training import save_checkpoint
    from torchrl_aui.training.checkpoint import td_to_plain

    bench = _load_benchmark("halfcheetah")
    run = tmp_path / "seed0"
    run.mkdir()
    with open(run / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["iteration", "episode_reward", "replan_rate", "plan_flops", "plan_time",
                                               "train_time", "episode_time", "wall_time", "steps", "replans",
                                               "gate_time", "iteration_time"])
        writer.writeheader()
        for i in range(3):
            writer.writerow({"iteration": i, "episode_reward": 10.0 * i, "replan_rate": 0.5, "plan_flops": 1.0,
                             "plan_time": 1.0, "train_time": 1.0, "episode_time": 1.0, "wall_time": 1.0 + i,
                             "steps": 4, "replans": 2, "gate_time": 0.0, "iteration_time": 1.0})
    obs = torch.zeros(8, 18)  # two episodes in the buffer: upright, then flipped from its third step on
    obs[6:, 2] = math.pi
    save_checkpoint(run / "checkpoint.pt", {"buffer": td_to_plain(TensorDict({"observation": obs}, batch_size=[8]))})
    table = bench.main(["--runs", str(tmp_path), "--out", str(tmp_path / "report")])
    rows = list(csv.DictReader(open(tmp_path / "report" / "learning.csv")))
    assert [(r["upside_down"], r["flip_step"]) for r in rows] == [("0.0", "-1"), ("0.5", "2"), ("", "")]
    assert [r["pitch_max"] for r in rows][::2] == ["0.0", ""] and float(rows[1]["pitch_max"]) == pytest.approx(math.pi)
    assert table.splitlines()[-1].endswith("|  |")  # episode 2 is past the buffer, so no count of the seed


def test_halfcheetah_true_model_steps_exactly_like_the_env_and_plans_with_it(tmp_path):
    import csv

    import numpy as np

    from torchrl_aui.tasks.halfcheetah import PetsHalfCheetahEnv

    bench = _load_benchmark("halfcheetah_true_model")
    env = PetsHalfCheetahEnv()
    obs, _ = env.reset(seed=3)
    truth = bench.TrueDynamics()
    actions = np.array([[0.4, -0.2, 0.9, -1.0, 0.1, 0.5], [1.5, 0.0, 0.0, 0.0, 0.0, 0.0]])
    predicted = truth.step(np.stack([obs, obs]), actions)
    for i, action in enumerate(actions):
        env.reset(seed=3)
        real, *_ = env.step(np.clip(action, -1.0, 1.0))
        np.testing.assert_allclose(predicted[i], real, rtol=0, atol=1e-9)
    out = tmp_path / "true.csv"
    rows = bench.main(["--set", "population=8", "elites=2", "iterations=1", "plan_horizon=3", "--seeds", "0",
                       "--steps", "4", "--out", str(out)])
    assert rows[0]["steps"] == 4 and rows[0]["overrides"] == "population=8 elites=2 iterations=1 plan_horizon=3"
    assert rows[0]["model"] == "true dynamics"

    from torchrl_aui.training import train

    train("pets_halfcheetah", "icem_clamp", episodes=1, seed=0, out_dir=tmp_path / "run", progress=False, logger=None,
          task_horizon=20, population=8, elites=2, iterations=1, particles=5, epochs=1, hidden=16)
    learned = bench.main(["--checkpoint", str(tmp_path / "run" / "checkpoint.pt"), "--set", "plan_horizon=3",
                          "--seeds", "0", "--steps", "4", "--out", str(out)])
    assert learned[0]["preset"] == "checkpoint" and learned[0]["reward"] != rows[0]["reward"]
    assert [r["model"] == "true dynamics" for r in csv.DictReader(open(out))] == [True, False]


def test_model_fit_scores_the_runs_model_and_refits_on_the_episode_it_never_trained_on(tmp_path, capsys):
    import csv

    from torchrl_aui.training import train

    bench = _load_benchmark("model_fit")
    run = tmp_path / "run"
    train("test_point1d", "cpu", out_dir=run, episodes=2, seed=0, progress=False, logger=None, keep_checkpoints=[1])
    args = ["--checkpoint", str(run / "checkpoint_ep1.pt"), "--data", str(run / "checkpoint.pt"),
            "--extra-epochs", "3", "--fresh", "2x8:2", "--out", str(tmp_path / "fit.csv")]
    rows = bench.main(args)
    assert [(r["model"], r["epochs"], r["train_episodes"], r["test_episode"]) for r in rows] == [
        ("run", 0, 2, 2), ("run+3", 3, 2, 2), ("2x8:2", 2, 2, 2)]
    assert rows[0]["fit_s"] == 0.0 and rows[1]["fit_s"] > 0 and rows[2]["hidden"] == 8
    assert rows[1]["test_mse"] != rows[0]["test_mse"] and rows[2]["flops_per_row"] < rows[0]["flops_per_row"]
    assert all(r["ole_horizon_p90"] >= r["ole_horizon_median"] >= 0 for r in rows)
    assert [r["model"] for r in csv.DictReader(open(tmp_path / "fit.csv"))] == ["run", "run+3", "2x8:2"]
    with pytest.raises(SystemExit, match="episode 3 .* is not there yet"):
        bench.main(["--checkpoint", str(run / "checkpoint.pt"), *args[2:]])
    with pytest.raises(SystemExit, match="no weight decays known for 7 layers"):
        bench.main([*args[:-4], "--fresh", "7x8:1"])
    train("test_point1d", "cpu", out_dir=tmp_path / "other", episodes=2, seed=1, progress=False, logger=None)
    with pytest.raises(SystemExit, match="not a checkpoint of the run"):
        bench.main([*args[:2], "--data", str(tmp_path / "other" / "checkpoint.pt"), *args[4:]])


def test_refresh_timing_interleaves_the_settings_in_one_process(checkpoint, tmp_path, monkeypatch):
    bench = _load_benchmark("refresh_timing")
    monkeypatch.setattr(bench.rf, "ICEM", {"planner": "icem", "population": 8, "elites": 2, "iterations": 2,
                                           "particles": 2})
    monkeypatch.setattr(bench.rf, "CHEAP", {"population": 4, "elites": 2, "iterations": 1})
    out = tmp_path / "timing.json"
    summary = bench.main(["--checkpoint", checkpoint, "--seeds", "0", "1", "--settings", "nskip0",
                          "refresh every step", "--out", str(out)])
    assert list(summary) == ["nskip0", "refresh every step"]
    assert summary["refresh every step"]["flops"] < summary["nskip0"]["flops"]
    assert all(v["plan_time"] > 0 for v in summary.values())
    record = json.loads(out.read_text())
    assert [(e["seed"], e["setting"]) for e in record["episodes"]] == [
        (0, "nskip0"), (0, "refresh every step"), (1, "nskip0"), (1, "refresh every step")]
    assert record["provenance"]["cpu_capability"]


def test_refresh_frontier_compares_graded_settings_with_nskip_at_equal_flops(checkpoint, tmp_path, monkeypatch):
    import csv

    from torchrl_aui.experiments import run_episode

    bench = _load_benchmark("refresh_frontier")
    monkeypatch.setattr(bench, "ICEM", {"planner": "icem", "population": 8, "elites": 2, "iterations": 2,
                                        "particles": 2})
    monkeypatch.setattr(bench, "CHEAP", {"population": 4, "elites": 2, "iterations": 1})
    monkeypatch.setattr(bench, "SETTINGS", {"nskip0": ("nskip:n=0", None), "nskip1": ("nskip:n=1", None),
                                            "nskip5": ("nskip:n=5", None),
                                            "refresh every step": ("nskip:n=24", "nskip:n=0"),
                                            "refresh every 2nd step": ("nskip:n=24", "nskip:n=1"),
                                            "fsa refresh": ("nskip:n=24", "fsa:c=0.5")})
    reference = tmp_path / "reference.jsonl"
    reference.write_text("".join(json.dumps(run_episode({"checkpoint": checkpoint, "spec": "baseline",
                                                         "seed": s})) + "\n" for s in (0, 1)))
    rows = bench.main(["--checkpoint", checkpoint, "--reference", str(reference), "--seeds", "0", "1",
                       "--out", str(tmp_path / "out")])
    by = {r["setting"]: r for r in rows}
    assert list(by) == ["nskip0", "nskip1", "nskip5", "refresh every step", "refresh every 2nd step", "fsa refresh"]
    graded = by["refresh every 2nd step"]
    assert 0 < graded["refresh_rate"] < 1 and graded["replan_rate"] < by["nskip5"]["replan_rate"]
    assert by["nskip5"]["flops_vs_pets_cem"] < by["nskip1"]["flops_vs_pets_cem"] < by["nskip0"]["flops_vs_pets_cem"]
    assert "diff_mean" in graded and "diff_mean" not in by["nskip1"]
    # only the gated refresh is held against the refresh schedules, at its own FLOPs
    assert "vs_schedule_mean" in by["fsa refresh"] and "vs_schedule_mean" not in graded
    low, high = sorted(by[s]["reward_mean"] for s in ("refresh every step", "refresh every 2nd step"))
    if not math.isnan(by["fsa refresh"]["vs_schedule_mean"]):
        assert low <= by["fsa refresh"]["schedule_reward_mean"] <= high
    assert len(list(csv.DictReader(open(tmp_path / "out" / "table.csv")))) == 6
    assert (tmp_path / "out" / "frontier.png").stat().st_size > 0
    monkeypatch.syspath_prepend(str(Path(bench.__file__).parent))  # as when the script runs from its folder
    frontier = tmp_path / "compute_frontier.csv"
    frontier.write_text("task,planner,gate,seeds,reward_mean,reward_std,flops_per_episode,flops_ratio_vs_pets_cem,"
                        "replan_rate\ncartpole,cem,baseline,10,176.8,0.7,8.3e12,1,1\n")
    again = bench.main(["--checkpoint", checkpoint, "--reference", str(reference), "--seeds", "0", "1",
                        "--out", str(tmp_path / "out"), "--csv", str(frontier)])  # resumes: nothing runs again
    assert again == rows
    written = list(csv.DictReader(open(frontier)))
    assert [(r["task"], r["refresh"]) for r in written[:2]] == [("cartpole", "none"), ("cartpole_seed1", "none")]
    assert written[-1]["gate"] == "nskip:n=24" and written[-1]["refresh"] == "fsa:c=0.5 population=4 elites=2 iterations=1"
    with pytest.raises(SystemExit, match="lacks PETS"):
        bench.main(["--checkpoint", checkpoint, "--reference", str(reference), "--seeds", "7",
                    "--out", str(tmp_path / "x")])
    assert len((tmp_path / "x" / "episodes.jsonl").read_text().splitlines()) == 6  # seed 7's episodes ran and wait for the reference
    with pytest.raises(SystemExit, match="rerun once"):  # no reference yet: the episodes are logged, no report
        bench.main(["--checkpoint", checkpoint, "--reference", str(tmp_path / "later.jsonl"), "--seeds", "0", "1",
                    "--out", str(tmp_path / "out")])
