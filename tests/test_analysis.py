"""The paper's table columns on synthetic runs with known answers, and the reports' refusals."""
import csv
import math
import json

import pytest
from conftest import load_script

from torchrl_aui.analysis import MissingRunsError, exp1_row, exp2_row, prediction_errors, skip_runs


def _rows(rewards, replan_rates, iteration_time, plan_time, steps=100):
    return [{"iteration": i, "episode_reward": r, "replan_rate": q, "replans": q * steps, "steps": steps,
             "iteration_time": iteration_time, "plan_time": plan_time, "gate_time": 0.0}
            for i, (r, q) in enumerate(zip(rewards, replan_rates))]


def test_skip_runs():
    assert skip_runs([True, False, False, True, True, False]) == [2, 0, 1]
    assert skip_runs([True] * 4) == [0, 0, 0, 0]
    nskip1 = [t % 2 == 0 for t in range(200)]
    assert sum(skip_runs(nskip1)) / len(skip_runs(nskip1)) == 1.0


def test_exp1_row_known_values():
    eps = [{"reward": r, "replans": rc, "steps": 200, "i": i, "wall": 2.0}
           for r, rc, i in [(170.0, 50, 3.0), (174.0, 40, 4.0), (178.0, 30, 5.0)]]
    row = exp1_row(eps)
    assert row["Rw"] == 174.0 and row["RwMin"] == 170.0 and row["RwMax"] == 178.0
    assert row["RwSTD"] == pytest.approx((32 / 3) ** 0.5)
    assert row["Rc"] == 40.0 and row["RcSTD"] == pytest.approx((200 / 3) ** 0.5)
    assert row["RcPer"] == pytest.approx(0.2)
    assert row["i mean"] == 4.0 and row["wall [s]"] == 6.0


def test_exp2_row_known_values():
    # seed 0 peaks at episode 2, seed 1 at episode 3 (row 0 is the random episode)
    runs = {0: _rows([-5, 50, 180, 170], [0, 1.0, 0.2, 0.1], 10.0, 8.0),
            1: _rows([-4, 60, 150, 182], [0, 1.0, 0.3, 0.1], 10.0, 8.0)}
    row = exp2_row(runs, baseline_episode_time=20.0)
    assert row["Rw"] == 181.0 and row["RwSTD"] == 1.0
    assert row["RcPer@Max"] == pytest.approx(0.15)  # (0.2 + 0.1) / 2
    assert row["EpN@Max"] == 2.5
    assert row["RelEp#@Max"] == pytest.approx((30 / 20 + 40 / 20) / 2)
    assert row["RelPlan@Max"] == pytest.approx((24 / 20 + 32 / 20) / 2)
    assert row["RcPer"] == pytest.approx((1.3 / 3 + 1.4 / 3) / 2)
    assert row["plan time [s]"] == 32.0 and row["wall [s]"] == 40.0


def test_exp2_row_refuses_incomplete():
    runs = {0: _rows([-5, 50, 180], [0, 1, 1], 1.0, 1.0)}
    with pytest.raises(MissingRunsError, match=r"missing seeds \[1, 2\]"):
        exp2_row(runs, 1.0, expected_seeds=[0, 1, 2])
    with pytest.raises(MissingRunsError, match="fewer than 5"):
        exp2_row(runs, 1.0, expected_episodes=5)


def test_exp2_report_names_missing_runs(tmp_path):
    report = load_script("examples", "exp2_report")
    (tmp_path / "experiment.json").write_text(json.dumps(
        {"task": "pets_cartpole", "preset": "cpu", "episodes": 2, "seeds": [0, 1],
         "methods": {"Baseline": "baseline", "NSKIP3": "nskip:n=3"}}))
    for label, seeds in (("Baseline", [0, 1]), ("NSKIP3", [0])):
        for seed in seeds:
            d = tmp_path / label / f"seed{seed}"
            d.mkdir(parents=True)
            rows = _rows([-5, 50, 100], [0, 1, 1], 1.0, 1.0)[: 3 if seed == 0 else 2]
            with open(d / "metrics.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
    with pytest.raises(SystemExit, match=r"Baseline seed 1 \(1/2 planner episodes\); NSKIP3 seed 1 \(0/2"):
        report.main(["--runs", str(tmp_path)])


def test_prediction_errors_reads_the_executed_plan_step():
    import torch
    from tensordict import TensorDict

    loc = torch.zeros(3, 4, 2)
    loc[0, 0] = torch.tensor([1.0, 0.0])
    loc[1, 2] = torch.tensor([0.0, 2.0])
    td = TensorDict({("plan", "obs", "loc"): loc, ("plan", "step"): torch.tensor([[0], [2], [3]]),
                     ("next", "observation"): torch.tensor([[4.0, 4.0], [0.0, 2.0], [3.0, 4.0]])}, [3])
    err, step = prediction_errors(td)
    assert step.tolist() == [0, 2, 3]
    assert torch.allclose(err, torch.tensor([5.0, 0.0, 5.0]))
    assert prediction_errors(TensorDict({}, [3])) is None


def test_paired_vs_nskip_interpolates_per_seed_and_gives_a_t_interval():
    from scipy import stats

    from torchrl_aui.analysis import interpolate_reward, paired_vs_nskip

    # N-Skip at 25 % and 20 % on three seeds; the gate replans 22.5 % on average
    nskip = [{"seed": s, "reward": w, "replans": rc, "steps": 200}
             for s, (w25, w20) in enumerate([(170.0, 160.0), (172.0, 150.0), (168.0, 166.0)])
             for rc, w in ((50, w25), (40, w20))]
    gate = [{"seed": s, "reward": w, "replans": rc, "steps": 200}
            for s, (w, rc) in enumerate([(171.0, 44), (160.0, 46), (168.0, 45)])]
    out = paired_vs_nskip(gate, nskip)
    assert out["replan_rate"] == 0.225 and out["seeds"] == 3
    base = [165.0, 161.0, 167.0]  # each seed's N-Skip line at 22.5 %
    assert interpolate_reward([(0.25, 172.0), (0.2, 150.0)], 0.225) == 161.0
    diff = [171.0 - 165.0, 160.0 - 161.0, 168.0 - 167.0]
    assert out["nskip_reward_mean"] == pytest.approx(sum(base) / 3)
    assert out["diff_mean"] == pytest.approx(sum(diff) / 3)
    half = stats.t.ppf(0.975, 2) * stats.tstd(diff) / 3 ** 0.5
    assert (out["diff_ci_low"], out["diff_ci_high"]) == pytest.approx((2 - half, 2 + half))
    assert out["nskip_between"] == (0.2, 0.25)


def test_paired_vs_nskip_outside_the_curve_and_missing_seeds():
    from torchrl_aui.analysis import paired_vs_nskip

    nskip = [{"seed": 0, "reward": 170.0, "replans": 50, "steps": 200},
             {"seed": 0, "reward": 160.0, "replans": 40, "steps": 200}]
    out = paired_vs_nskip([{"seed": 0, "reward": 100.0, "replans": 10, "steps": 200}], nskip)
    assert math.isnan(out["diff_mean"]) and math.isnan(out["nskip_reward_mean"])
    with pytest.raises(MissingRunsError, match=r"seeds \[1\]"):
        paired_vs_nskip([{"seed": 1, "reward": 1.0, "replans": 45, "steps": 200}], nskip)


def test_paired_episodes_pairs_by_seed_and_episode_with_a_t_interval():
    from torchrl_aui.analysis import paired_episodes

    def rows(*rewards):
        return [{"episode_reward": r} for r in (0.0, *rewards)]

    method = {0: rows(1.0, 4.0, 6.0), 1: rows(2.0, 3.0, 5.0), 2: rows(9.0, 9.0, 9.0)}
    base = {0: rows(1.0, 3.0, 4.0), 1: rows(0.0, 3.0, 4.0)}  # no seed 2: its episodes have no pair
    out = paired_episodes(method, base, first=2)
    assert out["pairs"] == 4 and out["reward_mean"] == pytest.approx(4.5)
    assert out["diff_mean"] == pytest.approx(1.0)  # differences 1, 2, 0, 1
    half = 3.182446305284263 * (2 / 3) ** 0.5 / 2  # t(0.975, 3) * sd / sqrt(4)
    assert (out["diff_ci_low"], out["diff_ci_high"]) == pytest.approx((1 - half, 1 + half))
    with pytest.raises(ValueError, match="first must be a planner episode"):
        paired_episodes(method, base, first=0)
    with pytest.raises(MissingRunsError, match="no episode pairs from episode 4 on"):
        paired_episodes(method, base, first=4)


def test_budget_decompose_splits_a_gap_into_model_and_decisions(tmp_path):
    import json

    from conftest import load_script

    bench = load_script("benchmarks", "budget_decompose")
    # the gate's model is 10 worse under every controller; the gate's decisions 3 worse on every model
    reward = {("NSKIP4", "NSKIP4"): 100.0, ("NSKIP4", "SPREAD@0.2"): 97.0,
              ("SPREAD", "NSKIP4"): 90.0, ("SPREAD", "SPREAD@0.2"): 87.0}
    for k in (0, 1):
        for model in ("NSKIP4", "SPREAD"):
            folder = tmp_path / f"{model}_seed{k}"
            folder.mkdir()
            lines = [json.dumps({"label": c, "seed": s, "reward": reward[model, c] + k + 0.5 * s,
                                 "replans": 40, "steps": 200})
                     for c in ("NSKIP4", "SPREAD@0.2") for s in (0, 1, 2)]
            (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    means, diffs = bench.main(["--runs", str(tmp_path), "--out", str(tmp_path / "out")])
    assert [row["model"] for row in means] == ["NSKIP4", "SPREAD"] and means[0]["NSKIP4"] == "101.0 (0.200)"
    by = {(d["effect"], d["under"]): d for d in diffs}
    assert by["model", "NSKIP4"]["diff"] == pytest.approx(-10.0) and by["model", "NSKIP4"]["pairs"] == 6
    assert by["decisions", "SPREAD model"]["diff"] == pytest.approx(-3.0)
    assert by["decisions", "NSKIP4 model"]["ci_low"] == pytest.approx(-3.0)  # no spread: a zero-width interval
    assert (tmp_path / "out" / "table.md").read_text().startswith("Mean reward")


def test_budget_stages_splits_each_online_gap_into_model_decisions_and_online(tmp_path, monkeypatch):
    import csv
    import json

    from conftest import ROOT, load_script

    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))  # as when the script runs from its folder
    bench = load_script("benchmarks", "budget_stages")
    # offline: N-Skip 100 on its own model, 95 on the gate's (model -5), the gate 97 there (decisions +2);
    # online: N-Skip 101, the gate 90 (gap -11), so the online part is (90 - 97) - (101 - 100) = -8
    offline = {("NSKIP4", "NSKIP4"): 100.0, ("FSA", "NSKIP4"): 95.0, ("FSA", "FSA@0.2"): 97.0}
    for k in (0, 1):
        for stage in (8, 10):
            for (model, label), reward in offline.items():
                folder = tmp_path / "offline" / f"{model}_ep{stage}_seed{k}"
                folder.mkdir(parents=True, exist_ok=True)
                with open(folder / "episodes.jsonl", "a") as f:
                    for s in (0, 1, 2):
                        f.write(json.dumps({"label": label, "seed": s, "reward": reward + k + (s - 1),
                                            "replans": 40, "steps": 200,
                                            "replanned": "1" * (15 + 3 * (s - 1)) + "0" * 185}) + "\n")
    fields = ["iteration", "episode_reward", "replan_rate", "plan_flops", "plan_time", "train_time", "episode_time",
              "wall_time", "steps", "replans", "gate_time", "iteration_time"]
    for name, reward in (("gate", 90.0), ("nskip", 101.0)):
        (tmp_path / name / "seed0").mkdir(parents=True)
        (tmp_path / name / "seed1").mkdir()
        for k in (0, 1):
            with open(tmp_path / name / f"seed{k}" / "metrics.csv", "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fields)
                writer.writeheader()
                for i in range(12):
                    writer.writerow({**dict.fromkeys(fields, 0), "iteration": i, "steps": 200,
                                     "episode_reward": reward + k if i in (8, 10) else -1.0})
            (tmp_path / name / f"seed{k}" / "decisions.jsonl").write_text("".join(
                json.dumps({"iteration": i, "replanned": "1" * 6 + "0" * 194}) + "\n" for i in range(12)))
    rows = bench.main(["--offline", str(tmp_path / "offline"), "--gate-online", str(tmp_path / "gate"),
                       "--nskip-online", str(tmp_path / "nskip"), "--gate-label", "FSA@0.2",
                       "--out", str(tmp_path / "out")])
    assert [(r["seed"], r["stage"]) for r in rows] == [(0, 8), (0, 10), (1, 8), (1, 10)]
    for r in rows:
        assert (r["online gap"], r["model"], r["decisions"], r["online"]) == pytest.approx((-11, -5, 2, -8))
    assert (rows[0]["online early rate"], rows[0]["offline early rate"]) == pytest.approx((0.2, 0.5))
    table = (tmp_path / "out" / "table.md").read_text()
    assert ("| all | 4 | -11.0 [-11.0, -11.0] | -5.0 [-5.0, -5.0] | +2.0 [+2.0, +2.0] | -8.0 [-8.0, -8.0] "
            "| 0.20 | 0.50 |") in table
    with pytest.raises(SystemExit, match="no \\(seed, stage\\)"):
        bench.main(["--offline", str(tmp_path / "offline"), "--gate-online", str(tmp_path / "nskip"),
                    "--nskip-online", str(tmp_path / "nskip"), "--gate-label", "other"])


def test_plan_age_bins_steps_and_rewards_by_the_age_of_the_plan_acted_on(tmp_path):
    bench = load_script("benchmarks", "plan_age")
    # N-Skip(1): ages 0,1,0,1...; the gate keeps its first plan 6 steps, then replans every step
    records = [{"label": "NSKIP1", "seed": 0, "reward": 8.0, "steps": 8, "replans": 4, "replanned": "10101010",
                "rewards": [1.0] * 8},
               {"label": "GATE", "seed": 0, "reward": 5.0, "steps": 8, "replans": 3, "replanned": "10000011",
                "rewards": [1.0, 1.0, 1.0, 0.5, 0.5, 0.0, 0.5, 0.5]},
               {"label": "GATE", "seed": 1, "reward": 8.0, "steps": 8, "replans": 8, "replanned": "1" * 8,
                "rewards": [1.0] * 8}]
    (tmp_path / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    rows = bench.main(["--episodes", str(tmp_path / "episodes.jsonl"), "--bins", "0", "2", "4",
                       "--out", str(tmp_path / "out"), "--labels", "GATE", "NSKIP1"])
    gate, nskip = rows
    assert (gate["label"], gate["seeds"], gate["longest"]) == ("GATE", 2, 6)
    assert gate["replan_rate"] == pytest.approx(11 / 16) and gate["episode_reward"] == pytest.approx(6.5)
    # the gate's ages: 0,1,2,3,4,5,0,0 and eight 0s -> bins 0-1: 12 steps, 2-3: 2, >= 4: 2
    assert (gate["share_0"], gate["share_2"], gate["share_4"]) == (12 / 16, 2 / 16, 2 / 16)
    assert gate["reward_2"] == pytest.approx(0.75) and gate["reward_4"] == pytest.approx(0.25)
    assert nskip["share_0"] == 1.0 and nskip["longest"] == 2 and math.isnan(nskip["reward_4"])
    table = (tmp_path / "out" / "table.md").read_text().splitlines()
    assert table[0].startswith("| method | seeds | rate |") and "age >= 4" in table[0] and table[2].startswith("| GATE |")
    assert (tmp_path / "out" / "plan_age.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="no episodes with per-step marks"):
        bench.main(["--episodes", str(tmp_path / "episodes.jsonl"), "--out", str(tmp_path / "o"), "--labels", "X"])


def test_plan_age_reads_online_runs_from_their_decisions_and_checkpoint_buffers(tmp_path):
    from torchrl_aui.experiments import read_metrics
    from torchrl_aui.training import train

    bench = load_script("benchmarks", "plan_age")
    for label, gate in (("NSKIP1", "nskip:n=1"), ("Baseline", "baseline")):
        train("test_point1d", "cpu", out_dir=tmp_path / "exp2" / label / "seed0", episodes=3, seed=0, gate=gate,
              progress=False, logger=None)
    rows = bench.main(["--runs", str(tmp_path / "exp2"), "--from-episode", "2", "--out", str(tmp_path / "out"),
                       "--labels", "NSKIP1", "Baseline"])
    nskip, pets = rows
    metrics = read_metrics(tmp_path / "exp2" / "NSKIP1" / "seed0" / "metrics.csv")
    assert (nskip["seeds"], nskip["longest"], nskip["share_0"]) == (1, 2, 1.0)
    assert nskip["replan_rate"] == pytest.approx(0.5, abs=0.02) and pets["replan_rate"] == 1.0
    # episodes 2 and 3 of the run: the buffer's rewards sum to the rewards metrics.csv logged
    assert nskip["episode_reward"] == pytest.approx((metrics[2]["episode_reward"] + metrics[3]["episode_reward"]) / 2,
                                                    rel=1e-5)
    records = bench.run_records(tmp_path / "exp2", 1, 2)
    assert sorted((r["label"], r["steps"]) for r in records) == sorted(
        [(label, int(metrics[1]["steps"])) for label in ("NSKIP1", "Baseline")] * 2)
    single = bench.run_records(tmp_path / "exp2" / "NSKIP1", 3)
    assert [(r["label"], r["reward"]) for r in single] == [("NSKIP1", pytest.approx(metrics[3]["episode_reward"]))]
