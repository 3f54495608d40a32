"""The warm-started CEM planner over the fused TS-inf rollout."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker

from torchrl_aui import keys as K
from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv, imagine
from torchrl_aui.tasks import get_task, make_env

LOW = torch.tensor([-1.0, -0.5])
HIGH = torch.tensor([1.0, 0.5])
MID = (LOW + HIGH) / 2
TARGET = torch.tensor([0.3, -0.2])


def _target_reward(obs, action, next_obs):
    return -(next_obs - TARGET).square().sum(-1)


def _planner(model, reward_fn=_target_reward, *, particles=1, low=LOW, high=HIGH, **kwargs):
    env = EnsembleModelEnv(model, reward_fn, low, high, particles=particles)
    kwargs.setdefault("planning_horizon", 3)
    kwargs.setdefault("population", 400)
    kwargs.setdefault("elites", 40)
    kwargs.setdefault("iterations", 10)
    return CEMPlanner(env, **kwargs)


def _stochastic_model(obs_dim=2, action_dim=2, ensemble_size=2):
    model = ProbabilisticEnsemble(obs_dim, action_dim, ensemble_size=ensemble_size, hidden=8, num_layers=1)
    with torch.no_grad():
        model.biases[-1][..., obs_dim:] = -2.0
    return model


def _optimal_plan(start, horizon):
    """For ``next = obs + action`` and reward ``-|next - TARGET|^2``: reach the target at once, then stay."""
    plan = torch.zeros(start.shape[0], horizon, 2)
    plan[:, 0] = TARGET - start
    return plan


STARTS = torch.tensor([[0.0, 0.0], [0.5, -0.3], [-0.4, 0.1]])


# ------------------------------------------------------------ optimisation
def test_cem_finds_the_analytic_optimum(linear_dynamics):
    planner = _planner(linear_dynamics(2))
    td = planner(TensorDict({"observation": STARTS.clone()}, [3]))
    optimum = _optimal_plan(STARTS, 3)
    assert ((optimum >= LOW) & (optimum <= HIGH)).all()
    torch.testing.assert_close(td["plan", "action"], optimum, atol=0.05, rtol=0)
    torch.testing.assert_close(td["action"], optimum[:, 0], atol=0.05, rtol=0)
    torch.testing.assert_close(td[K.PLAN_OBS_LOC], TARGET.expand(3, 3, 2), atol=0.1, rtol=0)
    assert (td[K.PLAN_REWARD_LOC] > -0.01).all()


def test_batched_rows_match_single_calls(linear_dynamics):
    planner = _planner(linear_dynamics(2))
    batched = planner(TensorDict({"observation": STARTS.clone()}, [3]))["plan", "action"]
    singles = torch.stack([planner(TensorDict({"observation": s.clone()}, []))["plan", "action"] for s in STARTS])
    torch.testing.assert_close(batched, singles, atol=0.08, rtol=0)
    torch.testing.assert_close(singles, _optimal_plan(STARTS, 3), atol=0.05, rtol=0)


def test_rows_are_planned_independently():
    """Changing the other rows' observations leaves a row's plan untouched (same random draws)."""
    planner = _planner(_stochastic_model(), particles=4, population=32, elites=4, iterations=3)
    obs = torch.randn(3, 2)
    other = obs.clone()
    other[1:] += 1.0
    torch.manual_seed(7)
    first = planner(TensorDict({"observation": obs}, [3]))
    torch.manual_seed(7)
    second = planner(TensorDict({"observation": other}, [3]))
    torch.testing.assert_close(first["plan", "action"][0], second["plan", "action"][0], atol=0, rtol=0)
    torch.testing.assert_close(first[K.PLAN_OBS_SCALE][0], second[K.PLAN_OBS_SCALE][0], atol=0, rtol=0)
    assert not torch.equal(first["plan", "action"][1:], second["plan", "action"][1:])


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_actions_stay_within_bounds_when_reward_pushes_outside(linear_dynamics, direction):
    push = torch.tensor([direction, -direction]) * 100.0
    seen = []

    def reward_fn(obs, action, next_obs):
        seen.append(action.clone())
        return (action * push).sum(-1)

    planner = _planner(linear_dynamics(2), reward_fn, population=64, elites=8, iterations=8)
    td = planner(TensorDict({"observation": STARTS.clone()}, [3]))
    candidates = torch.cat([a.reshape(-1, 2) for a in seen])
    for actions in (candidates, td["plan", "action"].reshape(-1, 2), td["action"]):
        assert (actions >= LOW).all() and (actions <= HIGH).all()
    progress = (td["plan", "action"] - MID) * push.sign() / ((HIGH - LOW) / 2)
    assert (progress > 0.2).all() and (progress <= 1).all()


# --------------------------------------------------------------- warm start
def _warm_expected(prev, step, is_init, mid):
    n, H, _ = prev.shape
    out = mid.expand(n, H, -1).clone()
    for i in range(n):
        if is_init is not None and is_init[i]:
            continue
        s = 1 if step is None else int(step[i]) + 1
        for t in range(H - s):
            out[i, t] = prev[i, t + s]
    return out


@pytest.mark.parametrize("with_step", [True, False])
@pytest.mark.parametrize("with_init", [True, False])
def test_initial_mean_shifts_previous_plan(linear_dynamics, batch_shape, with_step, with_init):
    H = 5
    planner = _planner(linear_dynamics(2), planning_horizon=H)
    n = batch_shape.numel()
    prev = torch.rand(*batch_shape, H, 2) * (HIGH - LOW) + LOW
    td = TensorDict({"observation": torch.zeros(*batch_shape, 2), ("plan", "action"): prev}, batch_shape)
    step = torch.tensor([0, 2, H])[:n].reshape(*batch_shape, 1) if n > 1 else torch.full((*batch_shape, 1), 1)
    is_init = torch.tensor([False, True, False])[:n].reshape(*batch_shape, 1)
    if with_step:
        td[K.PLAN_STEP] = step
    if with_init:
        td[K.IS_INIT] = is_init
    mean = planner._initial_mean(td, n)
    expected = _warm_expected(prev.reshape(n, H, 2), step.reshape(n) if with_step else None,
                              is_init.reshape(n) if with_init else None, MID)
    torch.testing.assert_close(mean, expected, atol=0, rtol=0)


def test_initial_mean_is_midpoint_without_usable_plan(linear_dynamics):
    planner = _planner(linear_dynamics(2), planning_horizon=4)
    td = TensorDict({"observation": torch.zeros(3, 2)}, [3])
    torch.testing.assert_close(planner._initial_mean(td, 3), MID.expand(3, 4, 2))
    td["plan", "action"] = torch.rand(3, 6, 2)
    torch.testing.assert_close(planner._initial_mean(td, 3), MID.expand(3, 4, 2))
    td["plan", "action"] = torch.rand(3, 4, 2)
    cold = _planner(linear_dynamics(2), planning_horizon=4, warm_start=False)
    torch.testing.assert_close(cold._initial_mean(td, 3), MID.expand(3, 4, 2))
    assert not torch.allclose(planner._initial_mean(td, 3), MID.expand(3, 4, 2))


def test_forward_optimises_from_the_warm_start(linear_dynamics, batch_shape, monkeypatch):
    H = 4
    planner = _planner(linear_dynamics(2), planning_horizon=H)
    starts = []

    def record(obs, mean):
        starts.append(mean.clone())
        return mean

    monkeypatch.setattr(planner, "optimise", record)
    n = batch_shape.numel()
    prev = torch.rand(*batch_shape, H, 2) * (HIGH - LOW) + LOW
    td = TensorDict({"observation": torch.zeros(*batch_shape, 2), ("plan", "action"): prev.clone(),
                     ("plan", "step"): torch.ones(*batch_shape, 1, dtype=torch.long),
                     "is_init": torch.zeros(*batch_shape, 1, dtype=torch.bool)}, batch_shape)
    out = planner(td)
    expected = _warm_expected(prev.reshape(n, H, 2), torch.ones(n), None, MID)
    torch.testing.assert_close(starts[0], expected)
    torch.testing.assert_close(out["plan", "action"].reshape(n, H, 2), expected)
    torch.testing.assert_close(out["action"].reshape(n, 2), expected[:, 0])
    assert (out[K.PLAN_STEP] == 0).all()
    out[K.IS_INIT] = torch.ones(*batch_shape, 1, dtype=torch.bool)
    planner(out)
    torch.testing.assert_close(starts[1], MID.expand(n, H, 2))


# ---------------------------------------------------------- keys and stats
def test_written_keys_and_shapes(batch_shape):
    H, O, A = 4, 2, 2
    planner = _planner(_stochastic_model(), particles=4, planning_horizon=H, population=16, elites=4,
                       iterations=2)
    td = planner(TensorDict({"observation": torch.randn(*batch_shape, O)}, batch_shape))
    assert td.batch_size == batch_shape
    expected = {
        K.ACTION: (A,), K.PLAN_ACTION: (H, A), K.PLAN_STEP: (1,),
        K.PLAN_OBS_LOC: (H, O), K.PLAN_OBS_SCALE: (H, O), K.PLAN_OBS_EPISTEMIC: (H, O),
        K.PLAN_OBS_ALEATORIC: (H, O), K.PLAN_OBS_MODEL_SCALE: (H, O), K.PLAN_REWARD_LOC: (H, 1),
        K.PLAN_REWARD_SCALE: (H, 1),
    }
    assert set(planner.out_keys) == set(expected)
    for key, shape in expected.items():
        assert td[key].shape == (*batch_shape, *shape), key
        assert torch.isfinite(td[key].float()).all(), key
    assert td[K.PLAN_STEP].dtype == torch.long and (td[K.PLAN_STEP] == 0).all()
    torch.testing.assert_close(td[K.ACTION], td[K.PLAN_ACTION][..., 0, :])
    assert planner.counters["plan_calls"] == 1
    assert planner.counters["plan_rows"] == batch_shape.numel()


def test_imagined_statistics(batch_shape):
    planner = _planner(_stochastic_model(ensemble_size=3), particles=6, planning_horizon=4, population=16,
                       elites=4, iterations=2)
    obs = torch.randn(*batch_shape, 2)
    td = planner(TensorDict({"observation": obs}, batch_shape))
    scale, epi, ale = td[K.PLAN_OBS_SCALE], td[K.PLAN_OBS_EPISTEMIC], td[K.PLAN_OBS_ALEATORIC]
    torch.testing.assert_close(scale.square(), epi.square() + ale.square(), atol=1e-6, rtol=1e-4)
    assert (scale > 0).all() and (epi >= 0).all() and (ale > 0).all()
    assert (td[K.PLAN_REWARD_SCALE] >= 0).all()
    # first plan step: every member starts from the real state
    E = planner.model.ensemble_size
    o = obs.reshape(1, -1, 2).expand(E, -1, -1)
    a = td[K.PLAN_ACTION][..., 0, :].reshape(1, -1, 2).expand(E, -1, -1)
    loc, var = planner.model.predict(o, a)
    torch.testing.assert_close(td[K.PLAN_OBS_LOC][..., 0, :].reshape(-1, 2), loc.mean(0))
    torch.testing.assert_close(epi[..., 0, :].reshape(-1, 2), loc.std(0, unbiased=False))
    torch.testing.assert_close(ale[..., 0, :].reshape(-1, 2), var.mean(0).sqrt())
    torch.testing.assert_close(td[K.PLAN_OBS_MODEL_SCALE][..., 0, :].reshape(-1, 2), var.mean(0).sqrt())
    assert (td[K.PLAN_OBS_MODEL_SCALE] <= scale * (1 + 1e-5)).all()


def test_model_scale_does_not_accumulate():
    """A model with a constant one-step std of 0.1: the mixture std grows with the horizon, the model std does not."""
    model = ProbabilisticEnsemble(2, 2, ensemble_size=2, hidden=8, num_layers=1)
    with torch.no_grad():
        for w in model.weights:
            w.zero_()
        for b in model.biases:
            b.zero_()
        model.biases[-1][..., :2] = 0.1
        model.biases[-1][..., 2:] = math.log(0.01)
    planner = _planner(model, particles=200, planning_horizon=6, population=8, elites=2, iterations=1)
    td = planner(TensorDict({"observation": torch.zeros(2)}, []))
    model_scale, scale = td[K.PLAN_OBS_MODEL_SCALE], td[K.PLAN_OBS_SCALE]
    torch.testing.assert_close(model_scale, torch.full_like(model_scale, 0.1), atol=1e-4, rtol=1e-3)
    assert (scale[-1] > 2 * scale[0]).all()  # sqrt(6) x 0.1 against 0.1, up to sampling noise


def test_imagined_scales_vanish_for_identical_noise_free_members(linear_dynamics):
    det = _planner(linear_dynamics(2, ensemble_size=2), particles=4, population=16, elites=4, iterations=2)
    td = det(TensorDict({"observation": STARTS.clone()}, [3]))
    for key in (K.PLAN_OBS_SCALE, K.PLAN_OBS_EPISTEMIC, K.PLAN_OBS_ALEATORIC, K.PLAN_REWARD_SCALE):
        torch.testing.assert_close(td[key], torch.zeros_like(td[key]))


# ---------------------------------------------------------- non-finite
def _increasing_reward(obs, action, next_obs):
    return next_obs[..., 0]


@pytest.mark.parametrize("source", ["reward_nan", "model_nan", "model_inf"])
def test_nonfinite_candidates_are_worst_and_counted(linear_dynamics, source):
    threshold = 0.5
    if source == "reward_nan":
        model = linear_dynamics(2)

        def reward_fn(obs, action, next_obs):
            r = _increasing_reward(obs, action, next_obs)
            return torch.where(action[..., 0] > threshold, torch.full_like(r, float("nan")), r)
    else:
        kwarg = {"model_nan": "nan_above", "model_inf": "inf_above"}[source]
        model = linear_dynamics(2, **{kwarg: threshold})
        reward_fn = _increasing_reward
    planner = _planner(model, reward_fn, population=64, elites=8, iterations=6)
    with pytest.warns(RuntimeWarning, match="NaN or inf return"):
        td = planner(TensorDict({"observation": torch.zeros(3, 2)}, [3]))
    assert planner.counters["nonfinite"] > 0
    plan = td["plan", "action"]
    assert (plan[..., 0] <= threshold).all()
    assert (plan[..., 0, 0] > threshold - 0.25).all()
    for key in planner.out_keys:
        assert torch.isfinite(td[key].float()).all(), key


def test_imagine_marks_nonfinite_returns(linear_dynamics):
    model = linear_dynamics(1, nan_above=0.5)
    actions = torch.linspace(-1, 1, 9).view(1, 9, 1, 1).expand(2, 9, 3, 1)
    result = imagine(model, _increasing_reward, torch.zeros(2, 1), actions, 1)
    bad = actions[:, :, 0, 0] > 0.5
    assert result.num_nonfinite == int(bad.sum())
    assert torch.isneginf(result.returns[bad]).all()
    assert torch.isfinite(result.returns[~bad]).all()


def test_imagine_stops_counting_reward_after_termination(linear_dynamics):
    model = linear_dynamics(1)
    actions = torch.full((1, 2, 4, 1), 0.3)
    actions[0, 1] = -0.3

    def done(obs, action, next_obs):
        return next_obs[..., 0] > 0.5

    result = imagine(model, lambda o, a, n: torch.ones_like(n[..., 0]), torch.zeros(1, 1), actions, 1,
                     termination_fn=done)
    # candidate 0 passes 0.5 on its second step, which still counts; candidate 1 never does
    torch.testing.assert_close(result.returns, torch.tensor([[2.0, 4.0]]))


# ------------------------------------------------------------- bad input
def test_constructor_validates_sizes(linear_dynamics):
    model = linear_dynamics(2)
    with pytest.raises(ValueError, match="elites"):
        _planner(model, population=8, elites=9)
    with pytest.raises(ValueError, match="elites"):
        _planner(model, population=8, elites=0)
    with pytest.raises(ValueError, match="planning_horizon"):
        _planner(model, planning_horizon=0)
    with pytest.raises(ValueError, match="population and iterations"):
        _planner(model, iterations=0)
    with pytest.raises(ValueError, match="alpha"):
        _planner(model, alpha=1.0)
    with pytest.raises(TypeError, match="EnsembleModelEnv"):
        CEMPlanner(make_env("pets_cartpole"), planning_horizon=3)


def test_wrong_observation_shape_raises(linear_dynamics):
    planner = _planner(linear_dynamics(2))
    with pytest.raises(ValueError, match=r"\[\*batch, 2\]"):
        planner(TensorDict({"observation": torch.zeros(3, 3)}, [3]))
    with pytest.raises(ValueError, match="batch"):
        planner(TensorDict({"observation": torch.zeros(3, 2)}, []))


def test_float64_observations_are_accepted(linear_dynamics):
    planner = _planner(linear_dynamics(2), population=32, elites=4, iterations=2)
    td = planner(TensorDict({"observation": STARTS.double()}, [3]))
    assert td["action"].dtype == torch.float32
    assert td[K.PLAN_OBS_LOC].shape == (3, 3, 2)


# ------------------------------------------------------- as a TorchRL policy
def _tiny_cartpole_planner(**overrides):
    task = get_task("pets_cartpole")
    preset = task.preset("cpu").replace(ensemble_size=2, hidden=8, num_layers=1, weight_decays=(0.0, 0.0),
                                        particles=2, population=8, elites=2, iterations=1, plan_horizon=3)
    preset = preset.replace(**overrides)
    return make_planner(task, make_model(task, preset), preset)


def test_planner_as_policy_in_env_rollout():
    planner = _tiny_cartpole_planner()
    env = make_env("pets_cartpole", seed=0)
    td = env.rollout(5, policy=planner)
    assert td.shape == (5,)
    assert (td["action"].abs() <= 3.0).all()
    assert td[K.PLAN_ACTION].shape == (5, 3, 1)
    assert td[K.PLAN_OBS_LOC].shape == (5, 3, 4)
    assert td["next", "observation"].shape == (5, 4)
    assert planner.counters["plan_calls"] == 5
    torch.testing.assert_close(td["action"], td[K.PLAN_ACTION][:, 0])


def test_warm_start_survives_rollout_with_primer(monkeypatch):
    planner = _tiny_cartpole_planner()
    env = make_env("pets_cartpole", seed=0)
    env.append_transform(InitTracker())
    env.append_transform(planner.make_tensordict_primer())
    starts = []
    optimise = planner.optimise

    def record(obs, mean):
        starts.append(mean.clone())
        return optimise(obs, mean)

    monkeypatch.setattr(planner, "optimise", record)
    td = env.rollout(4, policy=planner)
    assert td[K.IS_INIT].squeeze(-1).tolist() == [True, False, False, False]
    assert len(starts) == 4
    torch.testing.assert_close(starts[0][0], torch.zeros(3, 1))
    for t in range(1, 4):
        prev = td[K.PLAN_ACTION][t - 1]
        expected = torch.cat([prev[1:], torch.zeros(1, 1)])
        torch.testing.assert_close(starts[t][0], expected)


# ------------------------------------------------------------------ device
def test_cpu_device(linear_dynamics):
    planner = _planner(linear_dynamics(2), population=16, elites=4, iterations=2, device="cpu")
    td = planner(TensorDict({"observation": STARTS.clone()}, [3]))
    assert td["action"].device.type == "cpu"
    assert planner.action_low.device.type == "cpu"


def test_device_argument_moves_every_component():
    planner = _planner(_stochastic_model(), particles=2, device="meta")
    assert planner.model.device.type == "meta"
    assert planner.model.input_loc.device.type == "meta"
    assert planner.action_low.device.type == "meta" and planner.action_high.device.type == "meta"
    assert planner.env.device.type == "meta"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_device():
    planner = _planner(_stochastic_model(), particles=4, population=16, elites=4, iterations=2, device="cuda")
    td = planner(TensorDict({"observation": STARTS.cuda()}, [3], device="cuda"))
    for key in planner.out_keys:
        assert td[key].device.type == "cuda", key
    assert ((td["action"] >= LOW.cuda()) & (td["action"] <= HIGH.cuda())).all()
    cpu_obs = planner(TensorDict({"observation": STARTS.clone()}, [3]))
    assert cpu_obs["action"].device.type == "cuda"
