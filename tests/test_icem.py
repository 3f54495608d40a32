"""iCEM: colored noise, the planner's search and warm start, its presets, and every registered gate over it."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchrl_aui import keys as K
from torchrl_aui.experiments.options import check_planner, parse_planner
from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import BICHO, CB, FSA, FUT, GATES, NSkip, ReturnGap, Spread
from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.planners import PLAN_ELITES, CEMPlanner, EnsembleModelEnv, ICEMPlanner, colored_noise
from torchrl_aui.tasks import Preset, get_task, make_env
from torchrl_aui.training.checkpoint import CheckpointError
from torchrl_aui.training.online import _check_same_run, _preset_fields

LOW = torch.tensor([-1.0, -0.5])
HIGH = torch.tensor([1.0, 0.5])
TARGET = torch.tensor([0.3, -0.2])


def _target_reward(obs, action, next_obs):
    return -(next_obs - TARGET).square().sum(-1)


def _icem(model, *, particles=1, **kwargs):
    env = EnsembleModelEnv(model, _target_reward, LOW, HIGH, particles=particles)
    kwargs.setdefault("planning_horizon", 3)
    return ICEMPlanner(env, **kwargs)


# --------------------------------------------------------------- colored noise
@pytest.mark.parametrize("horizon", [1, 2, 7, 16])
@pytest.mark.parametrize("beta", [0.0, 2.0, 3.5])
def test_colored_noise_has_unit_variance(horizon, beta):
    x = colored_noise((40000,), horizon, beta)
    assert x.shape == (40000, horizon)
    torch.testing.assert_close(x.var(0), torch.ones(horizon), atol=0.05, rtol=0)
    torch.testing.assert_close(x.mean(0), torch.zeros(horizon), atol=0.03, rtol=0)


def test_colored_noise_spectrum_follows_beta():
    def lag1(x):
        return float((x[:, 1:] * x[:, :-1]).mean())

    white, pink, red = (colored_noise((20000,), 32, b) for b in (0.0, 1.0, 2.5))
    assert abs(lag1(white)) < 0.03 < lag1(pink) < lag1(red)
    power = torch.fft.rfft(red).abs().square().mean(0)
    freqs = torch.fft.rfftfreq(32)[1:-1]
    fit = torch.linalg.lstsq(torch.stack([freqs.log(), torch.ones_like(freqs)], 1), power[1:-1].log().unsqueeze(1))
    assert -3.0 < float(fit.solution[0]) < -2.0  # ~ -beta on a log-log axis


def test_colored_noise_bad_input():
    with pytest.raises(ValueError, match="beta must be a finite number >= 0"):
        colored_noise((2,), 5, -1.0)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        colored_noise((2,), 0, 1.0)


# ------------------------------------------------------------------- planner
def test_icem_finds_the_analytic_optimum(linear_dynamics):
    starts = torch.tensor([[0.0, 0.0], [0.5, -0.3]])
    planner = _icem(linear_dynamics(2), population=300, elites=30, iterations=8, noise_beta=0.0)
    td = planner(TensorDict({"observation": starts.clone()}, [2]))
    optimum = torch.zeros(2, 3, 2)
    optimum[:, 0] = TARGET - starts
    torch.testing.assert_close(td[K.PLAN_ACTION], optimum, atol=0.06, rtol=0)


def test_populations_and_counted_rows(linear_dynamics):
    planner = _icem(linear_dynamics(2, ensemble_size=2), particles=2, population=40, elites=6, iterations=4,
                    decay=1.5)
    assert planner.populations == [40, 26, 17, 12] and planner.kept == 2  # floor 2 * elites = 12
    td = planner(TensorDict({"observation": torch.zeros(3, 2)}, [3]))
    first = sum(planner.populations) + 3 * planner.kept + 1  # no stored elites at the first iteration
    rows = 3 * 2 * 3 * (first + 1)
    assert planner.counters["model_rows"] == rows
    assert planner.counters["flops"] == rows * planner.model.flops_per_row
    planner.reset_counters()
    planner(td)  # stored elites: one more kept set
    assert planner.candidates_per_plan == first + planner.kept
    assert planner.counters["model_rows"] == 3 * 2 * 3 * (planner.candidates_per_plan + 1)


def test_same_keys_as_cem_plus_the_elites(linear_dynamics):
    model = linear_dynamics(2)
    icem, cem = _icem(model, population=16, elites=4), CEMPlanner(
        EnsembleModelEnv(model, _target_reward, LOW, HIGH, particles=1), 3, 16, 4)
    assert set(icem.out_keys) == set(cem.out_keys) | {PLAN_ELITES}
    td = icem(TensorDict({"observation": torch.zeros(2, 2)}, [2]))
    for key in cem.out_keys:
        assert td[key].shape == cem(TensorDict({"observation": torch.zeros(2, 2)}, [2]))[key].shape
    assert td[PLAN_ELITES].shape == (2, icem.kept, 3, 2)
    assert set(icem.make_tensordict_primer().primers.keys(True, True)) == set(icem.out_keys) - {K.ACTION}


def test_samples_stay_within_bounds(linear_dynamics):
    planner = _icem(linear_dynamics(2), population=50, elites=5, iterations=2, noise_beta=3.0)
    seen = []
    evaluate = planner._evaluate
    planner._evaluate = lambda obs, samples: seen.append(samples) or evaluate(obs, samples)
    planner(TensorDict({"observation": torch.full((2, 2), 5.0)}, [2]))
    for samples in seen:
        assert ((samples >= LOW) & (samples <= HIGH)).all()


def test_execute_best_plans_the_best_candidate(linear_dynamics):
    planner = _icem(linear_dynamics(2), population=20, elites=4, iterations=3, execute_best=True)
    seen = []
    evaluate = planner._evaluate

    def spy(obs, samples):
        result = evaluate(obs, samples)
        seen.append((samples, result.returns))
        return result

    planner._evaluate = spy
    td = planner(TensorDict({"observation": torch.zeros(2, 2)}, [2]))
    samples = torch.cat([s for s, _ in seen], 1)
    returns = torch.cat([r for _, r in seen], 1)
    best = samples[torch.arange(2), returns.argmax(1)]
    torch.testing.assert_close(td[K.PLAN_ACTION], best)


def test_stored_elites_are_shifted_into_the_first_iteration(linear_dynamics):
    planner = _icem(linear_dynamics(2), population=12, elites=4, iterations=1, keep_elites=0.5)
    td = planner(TensorDict({"observation": torch.zeros(2, 2)}, [2]))
    stored = td[PLAN_ELITES].clone()
    td[K.PLAN_STEP] = torch.tensor([[0], [1]])
    seen = []
    evaluate = planner._evaluate
    planner._evaluate = lambda obs, samples: seen.append(samples) or evaluate(obs, samples)
    planner(td)
    kept = seen[0][:, 12:14]
    torch.testing.assert_close(kept[0, :, :2], stored[0, :, 1:])
    torch.testing.assert_close(kept[1, :, :1], stored[1, :, 2:])
    td[K.IS_INIT] = torch.tensor([[True], [False]])
    seen.clear()
    stored = td[PLAN_ELITES].clone()
    planner(td)
    assert not torch.equal(seen[0][0, 12:14, :2], stored[0, :, 1:])  # a reset row does not reuse them


@pytest.mark.parametrize("kwargs, match", [
    ({"decay": 0.9}, "decay must be >= 1"),
    ({"keep_elites": 1.5}, r"keep_elites must be a fraction in \[0, 1\]"),
    ({"keep_elites": -0.1}, r"keep_elites must be a fraction in \[0, 1\]"),
    ({"noise_beta": -0.5}, "noise_beta must be >= 0"),
    ({"noise_beta": float("nan")}, "noise_beta must be a finite number"),
    ({"execute_best": 1}, "execute_best must be True or False"),
    ({"elites": 20, "population": 10}, r"elites \(20\) must be in \[1, population=10\]"),
])
def test_constructor_validates(linear_dynamics, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _icem(linear_dynamics(2), **kwargs)


# --------------------------------------------------------------- every gate
def _gate(name: str):
    return {
        "nskip": lambda: NSkip(2),
        "fsa": lambda: FSA(0.9).calibrate(torch.linspace(0.0, 0.5, 20)),
        "cb": lambda: CB(1.5),
        "fut": lambda: FUT(4.0, 2),
        "bicho": lambda: BICHO(8.0, 3),
        "gap": lambda: ReturnGap(0.5, 3),
        "spread": lambda: Spread(0.1),
    }[name]()


@pytest.mark.parametrize("name", sorted(GATES))
def test_icem_runs_under_every_registered_gate(name):
    task = get_task("pets_cartpole")
    model = ProbabilisticEnsemble(task.obs_dim, task.action_dim, ensemble_size=2, hidden=8, num_layers=1,
                                  obs_preproc=task.obs_preproc)
    planner = make_planner(task, model, "icem_cpu", population=12, elites=3, iterations=2, particles=2,
                           plan_horizon=5)
    assert isinstance(planner, ICEMPlanner)
    gp = GatedPlanner(planner, _gate(name))
    td = gp.prepare_env(make_env(task)).rollout(12, gp)
    assert td[K.GATE_REPLAN][0].all() and td["action"].shape == (12, 1)
    assert ((td["action"] >= -3) & (td["action"] <= 3)).all()
    c = gp.counters
    assert c["plan_flops"] == c["plan_model_rows"] * model.flops_per_row > 0
    assert c["gate_flops"] == c["gate_model_rows"] * model.flops_per_row


def test_every_registered_gate_is_tested():
    assert set(GATES) == {"nskip", "fsa", "cb", "fut", "bicho", "gap", "spread"}


# ---------------------------------------------------------- presets, options
def test_presets_build_either_planner():
    task = get_task("pets_cartpole")
    model = make_model(task, "cpu")
    assert type(make_planner(task, model, "cpu")) is CEMPlanner
    icem = make_planner(task, model, "icem_cpu")
    assert type(icem) is ICEMPlanner and (icem.decay, icem.keep_elites, icem.noise_beta) == (1.25, 0.3, 2.0)
    assert type(make_planner(task, model, "cpu", planner="icem", execute_best=True)) is ICEMPlanner
    for name in ("icem_cpu", "icem_large"):
        base = task.preset(name.removeprefix("icem_"))
        assert task.preset(name).replace(planner="cem", population=base.population, elites=base.elites,
                                         iterations=base.iterations) == base  # the same model sizes


@pytest.mark.parametrize("change, match", [
    ({"planner": "mppi"}, r"planner must be one of \['cem', 'icem'\]"),
    ({"decay": 0.5}, "decay must be a finite number >= 1"),
    ({"keep_elites": 2.0}, r"keep_elites must be in \[0, 1\]"),
    ({"noise_beta": -1.0}, "noise_beta must be a finite number >= 0"),
    ({"execute_best": "yes"}, "execute_best must be True or False"),
])
def test_preset_validates_planner_fields(change, match):
    with pytest.raises(ValueError, match=match):
        get_task("pets_cartpole").preset("cpu").replace(**change)


def test_planner_options_take_the_planner_name():
    assert parse_planner("planner=icem,decay=1.5,execute_best=true") == {
        "planner": "icem", "decay": 1.5, "execute_best": True}
    with pytest.raises(ValueError, match="must be one of"):
        check_planner({"planner": "mppi"})
    with pytest.raises(ValueError, match="execute_best' must be true or false"):
        check_planner({"execute_best": 1})
    with pytest.raises(ValueError, match="must be a number"):
        check_planner({"population": "many"})


def test_resume_accepts_a_checkpoint_without_the_new_preset_fields(tmp_path):
    preset = get_task("pets_cartpole").preset("cpu")
    run = {"task": "pets_cartpole", "seed": 0, **_preset_fields(dataclasses.asdict(preset))}
    old = {k: v for k, v in run.items() if k not in {f"preset.{f}" for f in
                                                     ("planner", "decay", "keep_elites", "noise_beta", "execute_best")}}
    _check_same_run(tmp_path / "checkpoint.pt", {"run": old}, run)  # the defaults: the same run
    icem = {**run, **_preset_fields(dataclasses.asdict(preset.replace(planner="icem")))}
    with pytest.raises(CheckpointError, match=r"preset.planner: '\(not set\)' in the checkpoint, 'icem' now"):
        _check_same_run(tmp_path / "checkpoint.pt", {"run": old}, icem)
    legacy = {"task": "pets_cartpole", "seed": 0,
              "preset": {k: v for k, v in dataclasses.asdict(preset).items() if k != "planner"}}
    _check_same_run(tmp_path / "checkpoint.pt", legacy, run)
    assert Preset(**legacy["preset"]).planner == "cem"
