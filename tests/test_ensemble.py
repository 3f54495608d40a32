"""The probabilistic ensemble, its training utilities and TS-inf particle assignment."""
from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.models import (
    BootstrapBatches,
    EnsembleNLLLoss,
    ProbabilisticEnsemble,
    evaluate,
    fit_ensemble,
    split_holdout,
)
from torchrl_aui.planners import EnsembleModelEnv, imagine
from torchrl_aui.planners.imagine import check_particles
from torchrl_aui.tasks import get_task, make_env


def _small(obs_dim=4, action_dim=2, ensemble_size=3, **kwargs):
    kwargs.setdefault("hidden", 16)
    kwargs.setdefault("num_layers", 2)
    return ProbabilisticEnsemble(obs_dim, action_dim, ensemble_size=ensemble_size, **kwargs)


def _member_rollout(model, obs, actions):
    """Noise-free rollout of every member separately.

    Args:
        obs: ``[R, O]`` start states.
        actions: ``[R, H, A]``.

    Returns:
        ``[H, E, R, O]``: entry ``[t, e]`` is member ``e``'s state after ``t + 1`` steps.
    """
    E = model.ensemble_size
    state = obs.unsqueeze(0).expand(E, -1, -1)
    out = []
    for t in range(actions.shape[1]):
        state, _ = model.predict(state, actions[:, t].unsqueeze(0).expand(E, -1, -1))
        out.append(state)
    return torch.stack(out)


def _reward(obs, action, next_obs):
    return -next_obs.square().sum(-1) - 0.1 * action.square().sum(-1)


# ------------------------------------------------------------------ shapes
def test_tensordict_forward_shapes(batch_shape):
    model = _small()
    E = model.ensemble_size
    td = TensorDict({"observation": torch.randn(*batch_shape, 4), "action": torch.randn(*batch_shape, 2)},
                    batch_shape)
    out = model(td)
    loc, scale = out["ensemble", "loc"], out["ensemble", "scale"]
    assert loc.shape == scale.shape == (*batch_shape, E, 4)
    assert (scale > 0).all()
    obs = td["observation"].reshape(1, -1, 4).expand(E, -1, -1)
    act = td["action"].reshape(1, -1, 2).expand(E, -1, -1)
    ref_loc, ref_var = model.predict(obs, act)
    torch.testing.assert_close(loc.reshape(-1, E, 4), ref_loc.transpose(0, 1))
    torch.testing.assert_close(scale.reshape(-1, E, 4), ref_var.sqrt().transpose(0, 1))


@pytest.mark.parametrize("n", [1, 7])
def test_predict_shapes_with_task_processing(n):
    task = get_task("pets_cartpole")
    model = make_model(task, task.preset("cpu").replace(ensemble_size=2, hidden=8, num_layers=1,
                                                        weight_decays=(0.0, 0.0)))
    assert model.in_dim == 6 and model.out_dim == 4
    loc, var = model.predict(torch.randn(2, n, 4), torch.randn(2, n, 1))
    assert loc.shape == var.shape == (2, n, 4)
    assert (var > 0).all()


def test_predict_is_obs_postproc_of_raw_mean():
    model = _small()
    obs, act = torch.randn(3, 5, 4), torch.randn(3, 5, 2)
    mean, logvar = model.raw(model.features(obs, act))
    loc, var = model.predict(obs, act)
    torch.testing.assert_close(loc, obs + mean)
    torch.testing.assert_close(var, logvar.exp())


def test_members_have_independent_initial_weights():
    model = _small(ensemble_size=4, hidden=32)
    for w, b in zip(model.weights, model.biases):
        flat = w.detach().flatten(1)
        std = 1.0 / (2.0 * math.sqrt(w.shape[1]))
        assert flat.abs().max() <= 2 * std + 1e-6
        for i in range(4):
            for j in range(i + 1, 4):
                assert not torch.allclose(flat[i], flat[j])
                corr = torch.corrcoef(torch.stack([flat[i], flat[j]]))[0, 1]
                assert corr.abs() < 0.3
        assert (b == 0).all()
    loc, _ = model.predict(torch.randn(1, 10, 4).expand(4, -1, -1), torch.randn(1, 10, 2).expand(4, -1, -1))
    assert loc.var(0).mean() > 0


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3, 1e6])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_logvar_stays_within_bounds_for_extreme_inputs(scale, sign):
    model = _small()
    low = torch.tensor([-10.0, -5.0, -3.0, -8.0])
    high = torch.tensor([0.5, 0.0, -1.0, 0.2])
    with torch.no_grad():
        model.max_logvar.copy_(high)
        model.min_logvar.copy_(low)
        model.biases[-1][..., 4:] = sign * scale
    _, logvar = model.raw(torch.randn(3, 20, model.in_dim) * scale)
    assert torch.isfinite(logvar).all()
    assert (logvar >= low).all()
    # PETS' two soft bounds: the outer softplus can lift a value at the upper
    # bound by at most log(1 + exp(min - max)) (3e-5 for the default bounds)
    assert (logvar <= high + torch.log1p(torch.exp(low - high)) + 1e-6).all()


def test_logvar_saturates_at_the_bounds():
    model = _small()
    for sign, bound in ((1.0, model.max_logvar), (-1.0, model.min_logvar)):
        with torch.no_grad():
            model.biases[-1][..., 4:] = sign * 1e4
        _, logvar = model.raw(torch.zeros(3, 2, model.in_dim))
        torch.testing.assert_close(logvar, bound.detach().expand_as(logvar), atol=1e-4, rtol=0)


def test_logvar_bounds_receive_gradients():
    model = _small()
    _, logvar = model.raw(torch.randn(3, 8, model.in_dim))
    logvar.sum().backward()
    assert model.max_logvar.grad is not None and model.max_logvar.grad.abs().sum() > 0
    assert model.min_logvar.grad is not None and model.min_logvar.grad.abs().sum() > 0


# -------------------------------------------------------------- normaliser
def test_fit_normaliser_standardises_features():
    model = _small()
    feats = torch.randn(500, model.in_dim) * torch.linspace(0.5, 5.0, model.in_dim) + 3.0
    feats[:, 2] = 7.0
    model.fit_normaliser(feats)
    z = (feats - model.input_loc) / model.input_scale
    torch.testing.assert_close(z.mean(0), torch.zeros(model.in_dim), atol=1e-4, rtol=0)
    expected_std = torch.ones(model.in_dim)
    expected_std[2] = 0.0
    torch.testing.assert_close(z.std(0, unbiased=False), expected_std, atol=1e-4, rtol=0)
    assert model.input_scale[2] == 1.0


def test_fit_normaliser_single_row_keeps_unit_scale():
    model = _small()
    row = torch.randn(1, model.in_dim)
    model.fit_normaliser(row)
    torch.testing.assert_close(model.input_loc, row[0])
    torch.testing.assert_close(model.input_scale, torch.ones(model.in_dim))


def test_fit_normaliser_rejects_nonfinite_and_misshaped_data():
    model = _small()
    feats = torch.randn(10, model.in_dim)
    feats[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model.fit_normaliser(feats)
    # 12 rows of in_dim + 1 = 7 features would reshape silently into 14 rows of 6
    with pytest.raises(ValueError, match=str(model.in_dim)):
        model.fit_normaliser(torch.randn(12, model.in_dim + 1))


def test_state_margin_clamps_predicted_means_to_the_widened_data_range():
    model = _small(state_margin=0.25)
    obs = torch.rand(50, model.obs_dim) * 4.0 - 2.0
    model.fit_state_bounds(obs)
    low, high = obs.min(0).values, obs.max(0).values
    torch.testing.assert_close(model.state_low, low - 0.25 * (high - low))
    torch.testing.assert_close(model.state_high, high + 0.25 * (high - low))
    with torch.no_grad():  # outputs far outside any data range
        model.biases[-1][..., : model.obs_dim].fill_(1e3)
        model.biases[-1][..., : model.obs_dim // 2].fill_(-1e3)
    free = _small()
    free.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("state_")})
    start = torch.zeros(3, 5, model.obs_dim)
    act = torch.zeros(3, 5, model.action_dim)
    loc, var = model.predict(start, act)
    free_loc, free_var = free.predict(start, act)
    assert bool((free_loc.abs() > 100).all())
    torch.testing.assert_close(loc, torch.maximum(torch.minimum(free_loc, model.state_high), model.state_low))
    torch.testing.assert_close(var, free_var)


def test_state_margin_is_off_by_default_and_fitted_by_training(cartpole_transitions):
    assert _small().state_margin is None and "state_low" not in _small().state_dict()
    _small().fit_state_bounds(torch.randn(4, 4))  # no margin: nothing to fit, no error
    preset = get_task("pets_cartpole").preset("cpu").replace(ensemble_size=2, hidden=8, num_layers=1,
                                                             weight_decays=(0.0, 0.0), state_margin=0.0)
    model = make_model("pets_cartpole", preset)
    fit_ensemble(model, cartpole_transitions[:100], epochs=1)
    seen = torch.cat([cartpole_transitions[:100]["observation"], cartpole_transitions[:100]["next", "observation"]])
    torch.testing.assert_close(model.state_low, seen.min(0).values)
    torch.testing.assert_close(model.state_high, seen.max(0).values)


@pytest.mark.parametrize("margin", [-0.1, float("inf"), float("nan"), "0.1"])
def test_state_margin_rejects_bad_values(margin):
    with pytest.raises(ValueError, match="state_margin"):
        _small(state_margin=margin)
    with pytest.raises(ValueError, match="state_margin"):
        get_task("pets_cartpole").preset("cpu").replace(state_margin=margin)


def test_unclamped_dims_stay_free_of_the_clamp_and_travel_with_the_preset():
    model = _small(state_margin=0.0, unclamped_dims=(1,))
    model.fit_state_bounds(torch.tensor([[0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0]]))
    assert model.state_low.tolist() == [0.0, -math.inf, 2.0, 3.0]
    assert model.state_high.tolist() == [1.0, math.inf, 3.0, 4.0]
    with torch.no_grad():
        model.biases[-1][..., : model.obs_dim].fill_(1e3)
    loc, _ = model.predict(torch.zeros(3, 5, model.obs_dim), torch.zeros(3, 5, model.action_dim))
    assert bool((loc[..., 1] > 100).all()) and bool((loc[..., [0, 2, 3]] <= 4.0).all())
    preset = get_task("pets_halfcheetah").preset("icem_clamp").replace(unclamped_dims=2)  # as --set gives it
    assert preset.unclamped_dims == (2,) and preset == get_task("pets_halfcheetah").preset("icem_clamp_pitch")
    assert make_model("pets_halfcheetah", preset).unclamped_dims == (2,)


@pytest.mark.parametrize("dims, margin, match", [((4,), 0.0, r"\[0, 4\)"), ((-1,), 0.0, r"\[0, 4\)"),
                                                 ((True,), 0.0, "indices"), ((1,), None, "needs state_margin")])
def test_unclamped_dims_rejects_bad_values(dims, margin, match):
    with pytest.raises(ValueError, match=match):
        _small(state_margin=margin, unclamped_dims=dims)


@pytest.mark.parametrize("dims, margin, match", [((-1,), 0.0, "indices"), ((2,), None, "needs state_margin")])
def test_preset_unclamped_dims_rejects_bad_values(dims, margin, match):
    with pytest.raises(ValueError, match=match):
        get_task("pets_cartpole").preset("cpu").replace(state_margin=margin, unclamped_dims=dims)


def test_fit_state_bounds_rejects_nonfinite_data():
    model = _small(state_margin=0.0)
    with pytest.raises(ValueError, match="finite"):
        model.fit_state_bounds(torch.tensor([[0.0, 1.0, float("nan"), 0.0]]))


# ------------------------------------------------------------- regulariser
def test_regularizer_value_and_gradients():
    decays = (1e-4, 2.5e-4, 5e-4)
    model = _small(weight_decays=decays)
    with torch.no_grad():
        model.max_logvar.uniform_(-1.0, 1.0)
        model.min_logvar.uniform_(-12.0, -8.0)
    reg = model.regularizer()
    expected = 0.01 * (model.max_logvar.sum() - model.min_logvar.sum())
    expected = expected + sum(d * 0.5 * w.square().sum() for d, w in zip(decays, model.weights))
    torch.testing.assert_close(reg, expected)
    reg.backward()
    for d, w, b in zip(decays, model.weights, model.biases):
        torch.testing.assert_close(w.grad, d * w.detach())
        assert b.grad is None
    torch.testing.assert_close(model.max_logvar.grad, torch.full((4,), 0.01))
    torch.testing.assert_close(model.min_logvar.grad, torch.full((4,), -0.01))


def test_regularizer_without_decay_is_the_logvar_term():
    model = _small()
    # PETS' initial bounds
    assert (model.max_logvar == 0.5).all() and (model.min_logvar == -10.0).all()
    torch.testing.assert_close(model.regularizer(), 0.01 * (model.max_logvar.sum() - model.min_logvar.sum()))


def test_weight_decays_length_is_checked():
    with pytest.raises(ValueError, match="3 values"):
        _small(weight_decays=(1e-4, 1e-4))


# ---------------------------------------------------------------- training
def test_loss_trains_member_e_on_row_e_only():
    model = _small()
    loss_fn = EnsembleNLLLoss(model)
    td = TensorDict({"observation": torch.randn(3, 6, 4), "action": torch.randn(3, 6, 2),
                     ("next", "observation"): torch.randn(3, 6, 4)}, [3, 6])
    out = loss_fn(td)
    assert set(out.keys()) == {"loss_nll", "loss_reg", "mse"}
    out["loss_nll"].backward()
    grads = [w.grad.clone() for w in model.weights]
    model.zero_grad()
    td2 = td.clone()
    td2["next", "observation"][1] += 5.0
    loss_fn(td2)["loss_nll"].backward()
    for g, w in zip(grads, model.weights):
        torch.testing.assert_close(w.grad[[0, 2]], g[[0, 2]])
        assert not torch.allclose(w.grad[1], g[1])


@pytest.fixture(scope="module")
def cartpole_transitions():
    torch.manual_seed(0)
    env = make_env("pets_cartpole", seed=0)
    return env.rollout(500, break_when_any_done=False).reshape(-1)


def test_trained_ensemble_beats_untrained_on_holdout(cartpole_transitions):
    task = get_task("pets_cartpole")
    preset = task.preset("cpu").replace(ensemble_size=3, hidden=32, num_layers=2,
                                        weight_decays=(1e-4, 2.5e-4, 5e-4))
    model = make_model(task, preset)
    train, hold = split_holdout(cartpole_transitions, 0.2, generator=torch.Generator().manual_seed(1))
    assert hold.shape[0] == 100 and train.shape[0] == 400
    untrained = copy.deepcopy(model)
    untrained.fit_normaliser(untrained.features(train["observation"], train["action"]))
    before = evaluate(untrained, hold)
    metrics = fit_ensemble(model, train, epochs=8, batch_size=32, generator=torch.Generator().manual_seed(2))
    after = evaluate(model, hold)
    assert after["nll"] < before["nll"] - 0.5
    assert after["mse"] < before["mse"]
    assert math.isnan(metrics["holdout_nll"])
    assert math.isfinite(metrics["train_nll"])


def test_fit_ensemble_reports_holdout_metrics(cartpole_transitions):
    model = make_model("pets_cartpole", get_task("pets_cartpole").preset("cpu").replace(
        ensemble_size=2, hidden=8, num_layers=1, weight_decays=(0.0, 0.0)))
    metrics = fit_ensemble(model, cartpole_transitions[:100], epochs=1, holdout_ratio=0.2)
    assert set(metrics) == {"train_nll", "train_mse", "holdout_nll", "holdout_mse"}
    assert all(math.isfinite(v) for v in metrics.values())


def test_split_holdout_partitions_data():
    data = TensorDict({"i": torch.arange(50)}, [50])
    train, hold = split_holdout(data, 0.3)
    assert hold.shape[0] == 15 and train.shape[0] == 35
    assert sorted(torch.cat([train["i"], hold["i"]]).tolist()) == list(range(50))
    capped, capped_hold = split_holdout(data, 0.5, max_holdout=4)
    assert capped_hold.shape[0] == 4 and capped.shape[0] == 46
    assert split_holdout(data, 0.0)[1].shape[0] == 0


@pytest.mark.parametrize("n,batch_size", [(64, 16), (50, 16)])
def test_bootstrap_batches(n, batch_size):
    E = 4
    batches = BootstrapBatches(n, E, batch_size)
    assert len(batches) == math.ceil(n / batch_size)
    seen = []
    for _ in range(2):
        epoch = list(batches.epoch())
        assert len(epoch) == len(batches)
        for k, idx in enumerate(epoch):
            expected = batch_size if k < len(epoch) - 1 else n - batch_size * (len(epoch) - 1)
            assert idx.shape == (E, expected)
            assert idx.dtype == torch.long
            assert idx.min() >= 0 and idx.max() < n
        seen.append(torch.cat(epoch, dim=1))
    for e in range(E):
        # every epoch reshuffles the same bootstrap sample of member e
        torch.testing.assert_close(seen[0][e].sort().values, batches.indices[e].sort().values)
        torch.testing.assert_close(seen[1][e].sort().values, batches.indices[e].sort().values)
        for f in range(e + 1, E):
            assert not torch.equal(seen[0][e].sort().values, seen[0][f].sort().values)
            assert not torch.equal(seen[0][e], seen[0][f])
    assert not torch.equal(seen[0], seen[1])
    # drawn with replacement: some index repeats, some is left out
    assert any(batches.indices[e].unique().numel() < n for e in range(E))


def test_bootstrap_batches_rejects_empty_data():
    with pytest.raises(ValueError, match="empty"):
        BootstrapBatches(0, 3, 8)


# ------------------------------------------------------ TS-inf assignment
class _MemberStamp(ProbabilisticEnsemble):
    """Noise-free members: member ``e`` appends the digit ``e + 1`` to a state holding a decimal code.

    Starting from 0, a particle's code spells the members that stepped it.
    """

    def __init__(self, ensemble_size):
        super().__init__(1, 1, ensemble_size=ensemble_size, hidden=1, num_layers=1)

    def predict(self, obs, action):
        digit = torch.arange(1, self.ensemble_size + 1, dtype=obs.dtype, device=obs.device)
        return obs * 10 + digit.view(-1, *[1] * (obs.dim() - 1)), torch.zeros_like(obs)


def _constant_digit(code):
    """The repeated digit of a code like 222, or 0 when its digits differ."""
    digit = torch.fmod(code, 10)
    length = torch.floor(torch.log10(code.clamp_min(1))) + 1
    repdigit = digit * (torch.pow(10.0, length) - 1) / 9
    return torch.where(code == repdigit, digit, torch.zeros_like(digit))


def test_imagine_keeps_every_particle_on_one_member():
    E, P, N, K, H = 3, 6, 2, 3, 4
    base = P * H + 1

    def reward_fn(obs, action, next_obs):
        digit = _constant_digit(next_obs[..., 0])
        return torch.where(digit > 0, torch.pow(float(base), digit - 1), torch.zeros_like(digit))

    result = imagine(_MemberStamp(E), reward_fn, torch.zeros(N, 1), torch.rand(N, K, H, 1), P)
    # the digit-d coefficient (in base P * H + 1) counts the steps that particles spent with
    # member d - 1 having never left it: m particles per member, all H steps
    expected = sum((P // E) * H * base**e for e in range(E)) / P
    torch.testing.assert_close(result.returns, torch.full((N, K), float(expected)))


def test_model_env_particle_p_is_stepped_by_member_p_mod_e(batch_shape):
    E, P, H = 3, 6, 4
    env = EnsembleModelEnv(_MemberStamp(E), _reward, -torch.ones(1), torch.ones(1), particles=P)
    td = env.reset(TensorDict({"observation": torch.zeros(*batch_shape, 1)}, batch_shape))
    for _ in range(H):
        td["action"] = torch.zeros(*batch_shape, 1)
        _, td = env.step_and_maybe_reset(td)
    codes = td["observation"][..., 0]
    expected = torch.tensor([float(str(p % E + 1) * H) for p in range(P)]).expand(*batch_shape, P)
    torch.testing.assert_close(codes, expected)


def test_imagine_matches_each_members_own_rollout(deterministic_ensemble):
    model = deterministic_ensemble(obs_dim=3, action_dim=2, ensemble_size=3)
    E, P, N, K, H = 3, 6, 2, 2, 4
    obs = torch.randn(N, 3)
    actions = torch.rand(N, K, H, 2) * 2 - 1
    result = imagine(model, _reward, obs, actions, P)
    ref = _member_rollout(model, obs.repeat_interleave(K, 0), actions.reshape(N * K, H, 2))
    # members must be distinguishable for the test to mean anything
    for e in range(E):
        for f in range(e + 1, E):
            assert (ref[:, e] - ref[:, f]).abs().max() > 0.05
    prev = torch.cat([obs.repeat_interleave(K, 0).expand(1, E, N * K, 3), ref[:-1]])
    step_actions = actions.reshape(N * K, H, 2).permute(1, 0, 2).unsqueeze(1)
    per_member = _reward(prev, step_actions, ref).sum(0).view(E, N, K)
    torch.testing.assert_close(result.returns, per_member.mean(0), atol=1e-5, rtol=1e-5)


def test_imagine_stats_separate_members_from_noise(deterministic_ensemble):
    model = deterministic_ensemble(obs_dim=3, action_dim=2, ensemble_size=3)
    obs, actions = torch.randn(2, 3), torch.rand(2, 1, 4, 2)
    im = imagine(model, _reward, obs, actions, 6, stats=True)
    ref = _member_rollout(model, obs, actions[:, 0])  # [H, E, N, O]
    torch.testing.assert_close(im.obs_loc[:, 0], ref.mean(1).transpose(0, 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(im.obs_epistemic[:, 0], ref.var(1, unbiased=False).transpose(0, 1),
                               atol=1e-5, rtol=1e-4)
    assert im.obs_aleatoric.max() < 1e-6
    assert im.obs_epistemic.max() > 1e-3


def test_model_env_matches_member_rollouts_and_imagine(deterministic_ensemble, batch_shape):
    model = deterministic_ensemble(obs_dim=3, action_dim=2, ensemble_size=3)
    E, P, H = 3, 6, 3
    env = EnsembleModelEnv(model, _reward, -torch.ones(2), torch.ones(2), particles=P)
    start = torch.randn(*batch_shape, 3)
    actions = torch.rand(H, *batch_shape, 2) * 2 - 1
    td = env.reset(TensorDict({"observation": start}, batch_shape))
    assert td["observation"].shape == (*batch_shape, P, 3)
    states, rewards = [], []
    for t in range(H):
        td["action"] = actions[t]
        out, td = env.step_and_maybe_reset(td)
        states.append(out["next", "observation"])
        rewards.append(out["next", "reward"])
    ref = _member_rollout(model, start.reshape(-1, 3), actions.reshape(H, -1, 2).transpose(0, 1))
    for t in range(H):
        for p in range(P):
            torch.testing.assert_close(states[t][..., p, :].reshape(-1, 3), ref[t, p % E], atol=1e-5, rtol=1e-5)
    assert rewards[0].shape == (*batch_shape, 1)
    im = imagine(model, _reward, start.reshape(-1, 3), actions.reshape(H, -1, 1, 2).permute(1, 2, 0, 3), P)
    total = torch.stack(rewards).sum(0).reshape(-1)
    torch.testing.assert_close(total, im.returns[:, 0], atol=1e-5, rtol=1e-5)


# --------------------------------------------------------------- bad input
def test_raw_rejects_wrong_feature_shapes():
    model = _small()
    for shape in [(2, 5, model.in_dim), (3, 5, model.in_dim + 1), (3, model.in_dim)]:
        with pytest.raises(ValueError, match="expected features of shape"):
            model.raw(torch.randn(*shape))


def test_predict_rejects_wrong_shapes():
    model = _small()
    with pytest.raises(ValueError, match="expected features of shape"):
        model.predict(torch.randn(3, 5, 5), torch.randn(3, 5, 2))
    with pytest.raises(ValueError, match="expected features of shape"):
        model.predict(torch.randn(2, 5, 4), torch.randn(2, 5, 2))


def test_forward_rejects_wrong_shapes():
    model = _small()
    td = TensorDict({"observation": torch.randn(5, 3), "action": torch.randn(5, 2)}, [5])
    with pytest.raises(ValueError, match=r"observation \[\.\.\., 4\]"):
        model(td)
    td = TensorDict({"observation": torch.randn(5, 4), "action": torch.randn(5, 1)}, [5])
    with pytest.raises(ValueError, match=r"action \[\.\.\., 2\]"):
        model(td)
    td = TensorDict({"observation": torch.randn(5, 4), "action": torch.randn(4, 2)}, [])
    with pytest.raises(ValueError, match="batch"):
        model(td)


def test_invalid_sizes_raise():
    with pytest.raises(ValueError, match="ensemble_size"):
        _small(ensemble_size=0)
    with pytest.raises(ValueError):
        _small(hidden=0)


@pytest.mark.parametrize("particles", [0, 4, 7])
def test_particles_not_a_multiple_of_e_raise(particles):
    model = _small(ensemble_size=3)
    with pytest.raises(ValueError, match="multiple of the ensemble size"):
        check_particles(particles, 3)
    with pytest.raises(ValueError, match="multiple of the ensemble size"):
        imagine(model, _reward, torch.randn(1, 4), torch.randn(1, 2, 3, 2), particles)
    with pytest.raises(ValueError, match="multiple of the ensemble size"):
        EnsembleModelEnv(model, _reward, -torch.ones(2), torch.ones(2), particles=particles)


def test_check_particles_returns_particles_per_member():
    assert check_particles(6, 3) == 2
    assert check_particles(5, 5) == 1


def test_make_planner_rejects_particles_not_multiple_of_e():
    task = get_task("pets_cartpole")
    preset = task.preset("cpu").replace(ensemble_size=2, hidden=8, num_layers=1, weight_decays=(0.0, 0.0))
    with pytest.raises(ValueError, match="multiple of the ensemble size"):
        make_planner(task, make_model(task, preset), preset, particles=3)


def test_make_planner_rejects_mismatched_dims_naming_both():
    task = get_task("pets_cartpole")
    model = _small(obs_dim=5, action_dim=2, ensemble_size=1)
    with pytest.raises(ValueError) as err:
        make_planner(task, model, particles=1)
    msg = str(err.value)
    assert "obs 5, action 2" in msg and "obs 4, action 1" in msg and "pets_cartpole" in msg


def test_imagine_noise_groups_share_the_noise():
    model = ProbabilisticEnsemble(3, 2, ensemble_size=2, hidden=8, num_layers=1)
    obs = torch.randn(2, 3)
    actions = torch.rand(2, 1, 5, 2)
    same = imagine(model, _reward, torch.cat([obs, obs]), actions.repeat(2, 1, 1, 1), 4, stats=True, noise_groups=2)
    torch.testing.assert_close(same.obs_loc[:2], same.obs_loc[2:], rtol=0, atol=0)
    torch.testing.assert_close(same.returns[:2], same.returns[2:], rtol=0, atol=0)
    apart = imagine(model, _reward, torch.cat([obs, obs]), actions.repeat(2, 1, 1, 1), 4, stats=True)
    assert not torch.equal(apart.obs_loc[:2], apart.obs_loc[2:])
    with pytest.raises(ValueError, match="must divide"):
        imagine(model, _reward, obs, actions, 4, noise_groups=3)


def test_state_clamp_benchmark_pairs_clamped_and_free_episodes(checkpoint, tmp_path):
    from conftest import load_script

    bench = load_script("benchmarks", "state_clamp")
    out = tmp_path / "clamp.csv"
    rows = bench.main(["--checkpoint", checkpoint, "--margins", "none", "0", "--seeds", "3", "4", "--steps", "6",
                       "--out", str(out)])
    assert [(r["margin"], r["seed"]) for r in rows] == [("none", 3), ("none", 4), (0.0, 3), (0.0, 4)]
    assert all(r["steps"] == 6 and math.isfinite(r["reward"]) and 0.0 <= r["outside"] <= 1.0 for r in rows)
    assert out.read_text().splitlines()[0] == ",".join(bench.FIELDS)
