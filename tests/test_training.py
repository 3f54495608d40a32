"""Online trainer: it learns on a tiny task, checkpoints round-trip, resume repeats the run."""
import math

import pytest
import torch
from conftest import Point1D

from torchrl_aui.training import CheckpointError, load_checkpoint, save_checkpoint, train


def run(tmp_path, name, **kw):
    return train("test_point1d", "cpu", out_dir=tmp_path / name, progress=False, logger=None, **kw)


def test_it_learns(tmp_path):
    res = run(tmp_path, "learn", seed=0, episodes=4)
    rewards = res.rewards
    assert len(rewards) == 5
    assert rewards[0] < -15  # random: the point stays near 0
    assert max(rewards[1:]) > -5  # planned: it drives to x = 1 (optimum about -1.2)


def test_metrics_and_checkpoint(tmp_path):
    res = run(tmp_path, "ckpt", seed=1, episodes=1)
    row = res.rows[-1]
    assert row["replan_rate"] == 1.0 and row["steps"] == 30
    assert row["plan_time"] > 0 and math.isfinite(row["holdout_nll"])
    assert row["episode_time"] >= row["plan_time"]
    ckpt = load_checkpoint(res.out_dir / "checkpoint.pt", task="test_point1d")
    assert ckpt["iteration"] == 1
    assert ckpt["buffer"]["batch_size"] == [60]
    state = res.model.state_dict()
    assert all(torch.equal(state[k], ckpt["model"][k]) for k in state)
    assert (res.out_dir / "metrics.csv").read_text().count("\n") == 3


def test_resume_repeats_uninterrupted_run(tmp_path):
    full = run(tmp_path, "full", seed=2, episodes=2)
    run(tmp_path, "part", seed=2, episodes=1)
    resumed = run(tmp_path, "part", seed=2, episodes=2, resume=True)
    assert resumed.rewards == full.rewards


def test_resume_keeps_the_last_rows_clock(tmp_path):
    run(tmp_path, "clock", seed=2, episodes=1)
    before = (tmp_path / "clock" / "metrics.csv").read_text().splitlines()
    resumed = run(tmp_path, "clock", seed=2, episodes=2, resume=True)
    after = (tmp_path / "clock" / "metrics.csv").read_text().splitlines()
    assert after[: len(before)] == before
    first, second = resumed.rows[1], resumed.rows[2]
    assert second["wall_time"] - second["iteration_time"] >= first["wall_time"]


def test_bad_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a torchrl_aui checkpoint"):
        load_checkpoint(foreign)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "torchrl_aui.checkpoint", "version": 1, "obj": Point1D}, evil)
    with pytest.raises(CheckpointError, match="other than tensors"):
        load_checkpoint(evil)
    other = save_checkpoint(tmp_path / "other.pt", {"task": "pets_cartpole"})
    with pytest.raises(CheckpointError, match="task 'pets_cartpole', not 'test_point1d'"):
        load_checkpoint(other, task="test_point1d")


def test_atomic_save_keeps_previous(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "c.pt", {"task": "x", "value": torch.ones(2)})

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, {"task": "x", "value": torch.zeros(2)})
    assert torch.equal(load_checkpoint(path)["value"], torch.ones(2))
    assert list(tmp_path.iterdir()) == [path]


def test_bad_arguments(tmp_path):
    with pytest.raises(KeyError, match="known tasks"):
        train("no_such_task", out_dir=tmp_path)
    with pytest.raises(KeyError, match="known presets"):
        train("test_point1d", "huge", out_dir=tmp_path)
    with pytest.raises(ValueError, match="elites"):
        train("test_point1d", "cpu", out_dir=tmp_path, elites=100)
    with pytest.raises(ValueError, match="episodes"):
        train("test_point1d", "cpu", out_dir=tmp_path, episodes=-1)


@pytest.mark.parametrize("gate", ["nskip:n=2", "fsa:c=0.9", "bicho:beta=0.5,lookahead=3", "fut:beta=0.5,lookahead=1"])
def test_online_run_with_gate(tmp_path, gate):
    res = run(tmp_path, gate.split(":")[0], seed=4, episodes=2, gate=gate)
    planned = res.rows[1:]
    assert all(r["steps"] == 30 for r in planned)
    assert all(1 <= r["replans"] <= 30 for r in planned)
    assert all(r["plan_calls"] == r["replans"] for r in planned)  # one env: one call per replan
    if gate.startswith("nskip"):
        assert [r["replans"] for r in planned] == [10, 10]
    if gate.startswith(("fut", "bicho")):
        assert all(r["gate_model_rows"] > 0 for r in planned)
    if gate.startswith("fsa"):
        assert res.policy.gate.errors.numel() == 90  # recalibrated on all 3 episodes' transitions


def test_accounting_adds_up(tmp_path):
    res = run(tmp_path, "acct", seed=5, episodes=2, gate="bicho:beta=0.5,lookahead=3")
    for prev, row in zip(res.rows, res.rows[1:]):
        parts = ("plan_time", "gate_time", "env_time", "other_time", "train_time", "log_time")
        wall = row["wall_time"] - prev["wall_time"]  # an independent clock
        assert sum(row[k] for k in parts) == pytest.approx(wall, rel=0.05)
        # plan, gate and env are timed directly; the collector's own overhead is the small rest
        assert 0 <= row["other_time"] < 0.5 * row["episode_time"]


def test_unknown_gate_lists_known(tmp_path):
    with pytest.raises(KeyError, match="known gates"):
        run(tmp_path, "bad", gate="nope:beta=1")


def test_keep_checkpoints_keeps_the_model_of_each_stage(tmp_path):
    train("test_point1d", "cpu", out_dir=tmp_path / "long", episodes=3, seed=0, progress=False, logger=None,
          keep_checkpoints=(1, 3), epochs=2)
    assert sorted(p.name for p in (tmp_path / "long").glob("checkpoint*.pt")) == [
        "checkpoint.pt", "checkpoint_ep1.pt", "checkpoint_ep3.pt"]
    train("test_point1d", "cpu", out_dir=tmp_path / "short", episodes=1, seed=0, progress=False, logger=None, epochs=2)
    kept, short = (load_checkpoint(tmp_path / d / name) for d, name in (("long", "checkpoint_ep1.pt"),
                                                                        ("short", "checkpoint.pt")))
    assert kept["iteration"] == short["iteration"] == 1
    assert all(torch.equal(kept["model"][k], short["model"][k]) for k in short["model"])


def test_graded_replanning_in_training_is_counted_in_metrics_and_decisions(tmp_path):
    import json

    refresh = {"gate": "nskip:n=0", "population": 6, "iterations": 1}
    res = run(tmp_path, "refresh", seed=3, episodes=2, gate="nskip:n=3", refresh=refresh)
    for row in res.rows[1:]:
        assert row["refreshes"] == row["steps"] - row["replans"] > 0  # every kept step is refreshed
        assert row["refresh_flops"] > 0 and row["refresh_model_rows"] > 0 and row["refresh_time"] > 0
        assert row["refresh_flops"] < row["plan_flops"] * row["refreshes"] / row["replans"]  # cheaper per call
        marks = list(zip(row["replanned"], row["refreshed"]))
        assert ("1", "1") not in marks and marks.count(("0", "1")) == row["refreshes"]
    decisions = [json.loads(line) for line in (res.out_dir / "decisions.jsonl").read_text().splitlines()]
    assert decisions[-1]["refreshed"] == res.rows[-1]["refreshed"]
    header = (res.out_dir / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[-4:] == ["refreshes", "refresh_model_rows", "refresh_flops", "refresh_time"]
    ckpt = load_checkpoint(res.out_dir / "checkpoint.pt")
    assert ckpt["run"]["refresh"] == {"gate": "NSkip(n=0)", "population": 6, "iterations": 1}
    assert json.loads((res.out_dir / "config.json").read_text())["refresh"] == ckpt["run"]["refresh"]
    with pytest.raises(CheckpointError, match="refresh"):
        run(tmp_path, "refresh", seed=3, episodes=3, gate="nskip:n=3", resume=True)
    plain = run(tmp_path, "plain", seed=3, episodes=1, gate="nskip:n=3")
    assert plain.rows[-1]["refreshes"] == 0 and "refreshed" not in plain.rows[-1]


@pytest.mark.parametrize("refresh, match", [({"population": 4}, "gate"),
                                            ({"gate": "nskip:n=0", "hidden": 4}, "not planner fields")])
def test_bad_refresh_settings(tmp_path, refresh, match):
    with pytest.raises(ValueError, match=match):
        run(tmp_path, "bad", episodes=1, refresh=refresh)
