"""Bad inputs and faults (issue #13): a NaN ensemble member, a diverging resume, bad bounds and specs,
unsafe or corrupt files, and a sweep log cut off by a crash."""
from __future__ import annotations

import csv
import dataclasses
import json
import warnings

import pytest
import torch
from conftest import TINY, Point1D, load_script, pin_log_variance
from tensordict import TensorDict
from torchrl.envs import GymEnv, StepCounter

from torchrl_aui import keys as K
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import FSA, NSkip, make_gate
from torchrl_aui.gates.registry import describe_gate
from torchrl_aui.io import LoadError, append_jsonl, load_file, read_json, read_jsonl, save_file
from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv, imagine
from torchrl_aui.tasks import Task, make_env, register_task
from torchrl_aui.tasks.task import check_task_horizon, env_episode_length
from torchrl_aui.training import CheckpointError, load_checkpoint, save_checkpoint, train
from torchrl_aui.training.online import METRICS

BAD = 2  # the poisoned member
HEALTHY = [0, 1, 3, 4]


def _reward(obs, action, next_obs):
    return -(next_obs - 1.0).square().sum(-1)


def five_and_four(seed=0):
    """A 5-member ensemble whose member 2 has NaN weights, and its 4 healthy members as an ensemble of 4."""
    torch.manual_seed(seed)
    five = pin_log_variance(ProbabilisticEnsemble(2, 2, ensemble_size=5, hidden=16, num_layers=2))
    four = pin_log_variance(ProbabilisticEnsemble(2, 2, ensemble_size=4, hidden=16, num_layers=2))
    with torch.no_grad():
        for small, big in zip([*four.weights, *four.biases], [*five.weights, *five.biases]):
            small.copy_(big[HEALTHY])
        for w in five.weights:
            w[BAD] = float("nan")
    return five, four


def planner_of(model, particles, **kwargs):
    env = EnsembleModelEnv(model, _reward, -torch.ones(2), torch.ones(2), particles=particles)
    kwargs.setdefault("planning_horizon", 6)
    return CEMPlanner(env, **kwargs)


# ------------------------------------------------------- a NaN ensemble member
@torch.no_grad()
def test_imagine_leaves_a_nan_member_out():
    five, four = five_and_four()
    obs, actions = torch.randn(3, 2), torch.rand(3, 70, 6, 2) * 2 - 1
    bad = imagine(five, _reward, obs, actions, 10, stats=True)  # 2 particles per member
    good = imagine(four, _reward, obs, actions, 8, stats=True)
    assert bad.num_nonfinite == 0 and bad.num_nonfinite_particles == 3 * 70 * 2
    assert bad.nonfinite_by_member.tolist() == [0, 0, 3 * 70 * 2, 0, 0]
    torch.testing.assert_close(bad.returns, good.returns, rtol=1e-5, atol=1e-5)
    for name in ("obs_loc", "obs_var", "obs_epistemic", "obs_aleatoric", "obs_model_var", "reward_loc",
                 "reward_var"):
        torch.testing.assert_close(getattr(bad, name), getattr(good, name), rtol=1e-4, atol=1e-5, msg=name)
    assert good.num_nonfinite_particles == 0 and good.nonfinite_by_member.tolist() == [0] * 4


@torch.no_grad()
def test_a_candidate_is_nonfinite_only_when_all_its_particles_are():
    five, _ = five_and_four()
    with torch.no_grad():
        five.weights[0][0] = float("nan")  # member 0 is bad on every candidate too
    actions = torch.rand(1, 4, 3, 2) * 2 - 1
    some = imagine(five, _reward, torch.zeros(1, 2), actions, 5)
    assert torch.isfinite(some.returns).all() and some.num_nonfinite == 0
    assert some.num_nonfinite_particles == 4 * 2
    for w in five.weights:
        w.fill_(float("nan"))
    none = imagine(five, _reward, torch.zeros(1, 2), actions, 5, stats=True)
    assert torch.isneginf(none.returns).all() and none.num_nonfinite == 4
    assert none.num_nonfinite_particles == 4 * 5


def test_what_a_particle_imagines_after_its_termination_does_not_count(linear_dynamics):
    def reward(obs, action, next_obs):  # NaN once the particle is past its end
        return torch.where(obs[..., 0] > 0.5, float("nan"), 1.0)

    result = imagine(linear_dynamics(1), reward, torch.zeros(1, 1), torch.full((1, 1, 4, 1), 0.3), 1,
                     termination_fn=lambda o, a, n: n[..., 0] > 0.5)
    assert result.returns.tolist() == [[2.0]] and result.num_nonfinite_particles == 0


def test_plan_with_a_nan_member_is_the_plan_of_the_four_healthy_members():
    five, four = five_and_four()
    obs = torch.randn(4, 2)
    # one CEM iteration draws the same candidates for both: the plans are the same
    plans = []
    for model, particles in ((five, 10), (four, 8)):
        torch.manual_seed(1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            td = planner_of(model, particles, population=64, elites=8, iterations=1)(
                TensorDict({"observation": obs.clone()}, [4]))
        plans.append(td)
    torch.testing.assert_close(plans[0][K.PLAN_ACTION], plans[1][K.PLAN_ACTION])
    for key in (K.PLAN_OBS_LOC, K.PLAN_OBS_SCALE, K.PLAN_REWARD_LOC):
        torch.testing.assert_close(plans[0][key], plans[1][key], rtol=1e-4, atol=1e-5)
    # more iterations draw other candidates; the plan is as good, under the healthy model, as the healthy one's
    for seed in range(3):
        five, four = five_and_four(seed)
        obs = torch.randn(4, 2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            bad = planner_of(five, 10, population=100, elites=10, iterations=5)(
                TensorDict({"observation": obs.clone()}, [4]))[K.PLAN_ACTION]
        good = planner_of(four, 8, population=100, elites=10, iterations=5)(
            TensorDict({"observation": obs.clone()}, [4]))[K.PLAN_ACTION]
        with torch.no_grad():
            score = lambda plans: imagine(four, _reward, obs, plans, 8).returns  # noqa: E731
            r_bad, r_good = score(bad.unsqueeze(1))[:, 0], score(good.unsqueeze(1))[:, 0]
            r_random = score(torch.rand(4, 256, 6, 2) * 2 - 1).mean(1)
        assert (r_good > r_random).all()
        assert (r_bad >= r_good - 0.2 * (r_good - r_random)).all(), (seed, r_bad, r_good, r_random)


def test_nonfinite_particles_warn_once_per_planner_and_are_counted():
    five, _ = five_and_four()
    planner = planner_of(five, 10, population=20, elites=4, iterations=3)
    td = TensorDict({"observation": torch.zeros(2, 2)}, [2])
    with pytest.warns(RuntimeWarning, match=r"per ensemble member: \[0, 0, 80, 0, 0\]"):
        planner(td.clone())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = planner(td.clone())
    assert not [w for w in caught if "CEMPlanner" in str(w.message)]
    per_call = 3 * 2 * 20 * 2  # iterations x rows x population x particles per member
    assert planner.counters["nonfinite_particles"] == 2 * per_call and planner.counters["nonfinite"] == 0
    for key in planner.out_keys:
        assert torch.isfinite(out[key].float()).all(), key
    with pytest.warns(RuntimeWarning, match="warns only once"):
        planner_of(five, 10, population=20, elites=4, iterations=3)(td.clone())


@pytest.mark.parametrize("batch, row, where", [((3,), 1, "row 1"), ((2, 3), 5, r"row \(1, 2\)"),
                                               ((), None, r"\(1 of 1 rows")])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_nonfinite_observation_raises_naming_key_and_row(batch, row, where, value):
    _, four = five_and_four()
    planner = planner_of(four, 4, population=8, elites=2, iterations=1)
    obs = torch.zeros(*batch, 2)
    obs.view(-1, 2)[row if row is not None else 0, 1] = value
    with pytest.raises(ValueError, match=rf"'observation' is not finite.*{where}"):
        planner(TensorDict({"observation": obs}, list(batch)))



def test_nonfinite_observation_of_a_replanning_row_names_its_row_in_the_full_batch():
    _, four = five_and_four()
    policy = GatedPlanner(planner_of(four, 4, population=8, elites=2, iterations=1), NSkip(2))
    td = policy(TensorDict({"observation": torch.zeros(3, 2), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    td["is_init"] = torch.tensor([[False], [False], [True]])  # only row 2 replans (its episode restarts)
    td["observation"][0, 0] = float("nan")  # a row that keeps its plan is not planned from
    td["observation"][2, 1] = float("inf")
    with pytest.raises(ValueError, match=r"GatedPlanner: 'observation' is not finite in row 2 \(1 of 1 rows"):
        policy(td)

NAN_TASK = register_task(
    dataclasses.replace(TINY, name="test_point1d_nan_reward",
                        reward_fn=lambda o, a, n: torch.where(a[..., 0] > 0.9, float("nan"),
                                                              -(n[..., 0] - 1.0).square())),
    overwrite=True,
)


def test_metrics_and_logger_count_nonfinite_particles(tmp_path):
    with pytest.warns(RuntimeWarning, match="NaN or inf return"):
        res = train(NAN_TASK, "cpu", episodes=1, seed=0, out_dir=tmp_path, progress=False, logger="csv")
    random, planned = res.rows
    assert random["nonfinite_particles"] == 0 and planned["nonfinite_particles"] > 0
    assert planned["nonfinite_particles"] >= planned["nonfinite"] * 2  # 2 particles per candidate
    assert "nonfinite_particles" in METRICS
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert float(rows[1]["nonfinite_particles"]) == planned["nonfinite_particles"]
    logged = [p for p in tmp_path.rglob("*nonfinite_particles*") if p.name != "metrics.csv"]
    assert logged, sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*"))


# -------------------------------------------------------------------- resume
def _run(tmp_path, **kw):
    return train("test_point1d", "cpu", out_dir=tmp_path / "run", progress=False, logger=None, **kw)


def test_resume_refuses_another_run_listing_every_difference(tmp_path):
    _run(tmp_path, seed=0, episodes=1)
    with pytest.raises(CheckpointError) as info:
        _run(tmp_path, seed=1, episodes=2, gate="nskip:n=3", population=20, resume=True)
    message = str(info.value)
    assert "seed: 0 in the checkpoint, 1 now" in message
    assert "gate: 'NSkip(n=0)' in the checkpoint, 'NSkip(n=3)' now" in message
    assert "preset.population: 30 in the checkpoint, 20 now" in message
    assert message.count(" in the checkpoint, ") == 3
    with pytest.raises(CheckpointError, match="refit_window: '\\(not set\\)' in the checkpoint, 2000 now"):
        _run(tmp_path, seed=0, episodes=2, gate="fsa:c=0.9", resume=True)


def test_resume_accepts_the_same_gate_given_another_way(tmp_path):
    full = train("test_point1d", "cpu", out_dir=tmp_path / "full", seed=3, episodes=2, gate="nskip:n=2",
                 progress=False, logger=None)
    _run(tmp_path, seed=3, episodes=1, gate="nskip:n=2")
    resumed = _run(tmp_path, seed=3, episodes=2, gate=NSkip(2), resume=True)
    assert resumed.rewards == full.rewards
    assert describe_gate(make_gate("baseline")) == describe_gate(NSkip(0))


def test_resume_of_a_checkpoint_without_the_run_record_checks_task_seed_and_preset(tmp_path):
    _run(tmp_path, seed=0, episodes=1)
    path = tmp_path / "run" / "checkpoint.pt"
    old = {k: v for k, v in load_checkpoint(path).items() if k not in ("run", "overrides", "format", "version")}
    save_checkpoint(path, old)
    with pytest.raises(CheckpointError, match="seed: 0 in the checkpoint, 1 now"):
        _run(tmp_path, seed=1, episodes=2, resume=True)
    assert len(_run(tmp_path, seed=0, episodes=2, resume=True).rows) == 3


def test_gate_description_ignores_learnt_state():
    gate = FSA(0.5)
    before = describe_gate(gate)
    gate.calibrate(torch.rand(50))
    assert describe_gate(gate) == before == "FSA(c=0.5, rule='percentile', window=None)"


# ---------------------------------------------------------------- validation
def _task(**kw):
    return Task(**{**dict(name="bounds", make_base_env=TINY.make_base_env, obs_dim=1, action_dim=2,
                          reward_fn=TINY.reward_fn, presets=TINY.presets), **kw})


@pytest.mark.parametrize("kw, match", [
    (dict(action_low=1.0, action_high=-1.0), r"action_low must be < action_high .* not in \[0, 1\]"),
    (dict(action_low=(-1.0, 2.0), action_high=(1.0, 1.0)), r"not in \[1\]: action_low=\[-1.0, 2.0\]"),
    (dict(action_low=float("nan"), action_high=1.0), r"action_low must be finite, got \[nan, nan\]"),
    (dict(action_low=-1.0, action_high=float("inf")), "action_high must be finite"),
    (dict(action_low=(-1.0, -1.0, -1.0), action_high=1.0), r"action_low must be .*action_dim=2.*shape \(3,\)"),
    (dict(action_low="low", action_high=1.0), "action_low must be a number or a sequence"),
    (dict(action_low=-1.0), "give both action_low and action_high"),
    (dict(action_dim=0), "action_dim must be an integer >= 1, got 0"),
])
def test_task_refuses_bad_bounds_naming_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        _task(**kw)


def test_planner_refuses_bad_bounds():
    _, four = five_and_four()
    env = EnsembleModelEnv(four, _reward, torch.ones(2), -torch.ones(2), particles=4)
    with pytest.raises(ValueError, match="action_low < action_high"):
        CEMPlanner(env, planning_horizon=3)


def test_make_env_checks_the_task_sizes():
    with pytest.raises(ValueError, match=r"the env's action has shape \(1,\) but the task declares \(2,\)"):
        make_env(_task(action_low=-1.0, action_high=1.0))


def test_task_horizon_must_fit_in_the_env_episode(tmp_path):
    env = make_env("test_point1d")
    assert env_episode_length(env) == 30
    check_task_horizon(TINY, TINY.preset("cpu").replace(task_horizon=20), env)  # shorter: allowed
    long = TINY.preset("cpu").replace(task_horizon=60)
    with pytest.raises(ValueError, match=r"task_horizon=60 is longer than the env's episode length \(30 steps\)"):
        check_task_horizon(TINY, long, env)
    with pytest.raises(ValueError, match="task_horizon=60"):
        train("test_point1d", long, episodes=1, out_dir=tmp_path, progress=False, logger=None)
    env.append_transform(StepCounter(12))
    assert env_episode_length(env) == 12
    assert env_episode_length(GymEnv("Pendulum-v1")) == 200


@pytest.mark.parametrize("field, value, match", [
    ("alpha", 1.0, r"alpha must be in \[0, 1\), got 1.0"),
    ("particles", 0, "particles must be an integer >= 1, got 0"),
    ("population", 2.5, "population must be an integer >= 1, got 2.5"),
    ("lr", float("nan"), "lr must be a finite number > 0"),
])
def test_preset_refuses_bad_fields(field, value, match):
    with pytest.raises(ValueError, match=match):
        TINY.preset("cpu").replace(**{field: value})


@pytest.mark.parametrize("spec, error, match", [
    ("fut:beta=abc,lookahead=1", ValueError, r"gate 'fut', parameter 'beta' must be a number, got 'abc'"),
    ("nskip:n=three", ValueError, r"gate 'nskip', parameter 'n' must be an integer, got 'three'"),
    ("fut:beta=-1,lookahead=1", ValueError, r"'fut:beta=-1,lookahead=1': FUT: beta must be >= 0"),
    ("bicho:beta=1,lookahead=0", ValueError, r"'bicho:beta=1,lookahead=0': BICHO: lookahead must be"),
    ("fut:beta=1,lookahead=1,scale=x", ValueError,
     r"^gate spec 'fut:beta=1,lookahead=1,scale=x': FUT: scale must be one of \('model', 'mixture'\)"),
    ("fut:beta=1,lookahead=1,bogus=2", TypeError,
     r"^gate spec 'fut:beta=1,lookahead=1,bogus=2': gate 'fut' takes \[.*\] and, as every gate, "
     r"\['max_age', .*\], got unknown \['bogus'\]"),
    ("fut:lookahead=1", TypeError, r"gate 'fut' needs \['beta'\]; it takes beta \(float\), lookahead \(int\)"),
    ("fut:beta=1,beta=2,lookahead=1", ValueError, "parameter 'beta' is given twice"),
    ("cb:=3", ValueError, "expected param=value"),
])
def test_gate_spec_errors_name_the_gate_and_the_parameter(spec, error, match):
    with pytest.raises(error, match=match):
        make_gate(spec)


def test_gate_spec_reads_none():
    assert make_gate("fsa:c=0.5,window=none").window is None


# ---------------------------------------------------------------- safe loader
def _bad_files(tmp_path):
    good = save_file(tmp_path / "good.pt", {"errors": torch.ones(3)})
    hostile = tmp_path / "hostile.pt"
    torch.save({"errors": Point1D}, hostile)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:40])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"hello world, not a torch file")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    return {"hostile": hostile, "truncated": truncated, "junk": junk, "empty": empty}


def test_safe_loader_names_the_file_and_never_advises_weights_only_false(tmp_path):
    for kind, path in _bad_files(tmp_path).items():
        for load, error in ((lambda p: load_file(p, what="cache"), LoadError), (load_checkpoint, CheckpointError)):
            with pytest.raises(error) as info:
                load(path)
            text = str(info.value)
            assert str(path) in text, kind
            assert "weights_only" not in text and "safe_globals" not in text, (kind, text)
            assert info.value.__cause__ is None and info.value.__suppress_context__, kind  # no torch text below
    with pytest.raises(LoadError, match="holds a Python object of type point1d_task.Point1D"):
        load_file(tmp_path / "hostile.pt")
    with pytest.raises(LoadError, match="no cache at"):
        load_file(tmp_path / "missing.pt", what="cache")
    with pytest.raises(LoadError, match=r"lacks the entries \['other'\]"):
        load_file(tmp_path / "good.pt", keys=["other"])
    assert torch.equal(load_file(tmp_path / "good.pt", keys=["errors"])["errors"], torch.ones(3))


def load_example(name):
    return load_script("examples", name)


# ------------------------------------------------------------------ jsonl log
def test_jsonl_reader_drops_a_half_written_last_line_and_the_writer_goes_on(tmp_path):
    log = tmp_path / "log.jsonl"
    assert read_jsonl(log) == []
    for i in range(3):
        append_jsonl(log, {"i": i, "x": [1.5, None]})
    whole = log.read_bytes()
    log.write_bytes(whole + json.dumps({"i": 3, "x": [0.0] * 50}).encode()[:37])  # kill -9 mid-write
    with pytest.warns(UserWarning, match=r"last line .* is incomplete"):
        assert [r["i"] for r in read_jsonl(log)] == [0, 1, 2]
    assert log.read_bytes() == whole  # cut off, so that the next record starts on its own line
    append_jsonl(log, {"i": 3})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert [r["i"] for r in read_jsonl(log)] == [0, 1, 2, 3]


def test_jsonl_without_final_newline_and_corrupt_lines(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text('{"i": 0}\n\n{"i": 1}')  # a whole last record without its newline: kept
    assert read_jsonl(log) == [{"i": 0}, {"i": 1}]
    append_jsonl(log, {"i": 2})
    assert read_jsonl(log) == [{"i": 0}, {"i": 1}, {"i": 2}]
    log.write_text('{"i": 0}\n{"i": \n{"i": 2}\n')
    with pytest.raises(LoadError, match=r"log\.jsonl, line 2: not a JSON record"):
        read_jsonl(log)



def test_json_documents_name_the_file(tmp_path, examples):
    path = tmp_path / "experiment.json"
    assert read_json(path, default={}) == {}
    with pytest.raises(LoadError, match="no experiment description at"):
        read_json(path, what="experiment description")
    path.write_bytes(b"\x80\x81 not json")
    report = load_example("exp2_report")
    with pytest.raises(LoadError, match=r"experiment description .*experiment\.json is not JSON"):
        report.main(["--runs", str(tmp_path)])

def test_exp1_sweep_resumes_after_a_crash_in_the_middle_of_a_line(checkpoint, tmp_path, examples):
    exp1 = load_example("exp1")
    args = ["--checkpoint", checkpoint, "--out", str(tmp_path), "--gates", "nskip:n=2"]
    exp1.main([*args, "--seeds", "0"])
    log = tmp_path / "episodes.jsonl"
    first = log.read_text()
    with open(log, "a") as f:
        f.write(first[: len(first) // 2].replace('"seed": 0', '"seed": 1'))
    with pytest.warns(UserWarning, match="incomplete"):
        exp1.main([*args, "--seeds", "0", "1"])
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(r["seed"] for r in records) == [0, 1]


def test_calibrate_resumes_after_a_crash_in_the_middle_of_a_line(checkpoint, tmp_path, examples):
    calibrate = load_example("calibrate")
    (tmp_path / "calibration.jsonl").write_text('{"spec": "nskip", "target": 0.5, "thre')
    args = ["--checkpoint", checkpoint, "--gates", "nskip", "--targets", "0.5", "--episodes", "1",
            "--iterations", "2", "--check-episodes", "1", "--out", str(tmp_path)]
    with pytest.warns(UserWarning, match="incomplete"):
        calibrate.main(args)
    (row,) = read_jsonl(tmp_path / "calibration.jsonl")
    assert row["spec"] == "nskip" and row["threshold"] == 1


# ------------------------------------------------------- the measuring script
def test_nan_member_script_runs_on_the_tiny_task(checkpoint, capsys):
    rows = load_example("nan_member").main(["--checkpoint", checkpoint, "--seeds", "0", "--member", "1"])
    (row,) = rows
    assert row["healthy"]["nonfinite_particles"] == 0 and row["poisoned"]["nonfinite_particles"] > 0
    assert row["poisoned"]["nonfinite"] == 0  # the other member always has a finite particle
    assert row["poisoned"]["steps"] == 30 and torch.isfinite(torch.tensor(row["poisoned"]["reward"]))
    assert "| 0 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="--member must be in"):
        load_example("nan_member").main(["--checkpoint", checkpoint, "--member", "5"])
