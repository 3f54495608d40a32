"""Unit tests of the replanning gates on hand-built tensordicts."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_aui import keys as K
from torchrl_aui.gates import (BICHO, CB, FSA, FUT, Budget, MaxAge, NSkip, Probe, ReplanGate, ReturnGap, Spread, Warmup,
                               make_gate)
from torchrl_aui.gates.calibrate import pooled_threshold, threshold_for_rate
from torchrl_aui.gates.projection import gaussian_kl
from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv, ICEMPlanner

torch.set_num_threads(1)

H, O, A = 6, 2, 1
DELTA = torch.tensor([0.1, -0.2])
FLOOR = 1e-6
TINY_VAR = math.exp(-30.0)


def constant_model(delta=DELTA, ensemble_size=1):
    """An ensemble predicting ``next = obs + delta`` with variance ~exp(-30), whatever the input."""
    model = ProbabilisticEnsemble(O, A, ensemble_size=ensemble_size, hidden=8, num_layers=1)
    with torch.no_grad():
        for w in model.weights:
            w.zero_()
        for b in model.biases:
            b.zero_()
        model.biases[-1][..., :O] = delta
        model.max_logvar.fill_(-30.0)
        model.min_logvar.fill_(-40.0)
    return model


def sum_reward(obs, action, next_obs):
    return next_obs.sum(-1)


@pytest.fixture(scope="module", params=["cem", "icem"])
def planner(request):
    """The planner the projection gates are bound to: every gate test runs with CEM and with iCEM."""
    env = EnsembleModelEnv(constant_model(), sum_reward, -torch.ones(A), torch.ones(A), particles=2)
    cls = {"cem": CEMPlanner, "icem": ICEMPlanner}[request.param]
    return cls(env, planning_horizon=H, population=8, elites=2, iterations=1)


def make_td(batch=(3,), steps=None, is_init=None, seed=0):
    """A tensordict with every planner output, random but fixed by ``seed``."""
    g = torch.Generator().manual_seed(seed)
    batch = tuple(batch)
    n = int(np.prod(batch)) if batch else 1
    if steps is None:
        steps = [k % (H - 1) for k in range(n)]
    steps = torch.as_tensor(steps, dtype=torch.long).reshape(*batch, 1)
    if is_init is None:
        is_init = torch.zeros(*batch, 1, dtype=torch.bool)
    td = TensorDict({
        K.OBSERVATION: torch.randn(*batch, O, generator=g),
        K.IS_INIT: torch.as_tensor(is_init).reshape(*batch, 1),
        K.PLAN_ACTION: torch.rand(*batch, H, A, generator=g) * 2 - 1,
        K.PLAN_OBS_LOC: torch.randn(*batch, H, O, generator=g),
        K.PLAN_OBS_SCALE: torch.rand(*batch, H, O, generator=g) + 0.5,
        K.PLAN_OBS_MODEL_SCALE: torch.rand(*batch, H, O, generator=g) + 0.2,
        K.PLAN_OBS_EPISTEMIC: torch.rand(*batch, H, O, generator=g) + 0.1,
        K.PLAN_REWARD_LOC: torch.randn(*batch, H, 1, generator=g),
        K.PLAN_REWARD_SCALE: torch.rand(*batch, H, 1, generator=g) + 0.5,
        K.PLAN_STEP: steps,
    }, list(batch))
    return td


def expected_kl(p_loc, p_var, q_loc, q_scale):
    q_var = q_scale**2 + FLOOR
    p_var = p_var + FLOOR
    return 0.5 * (np.log(q_var / p_var) + (p_var + (p_loc - q_loc) ** 2) / q_var - 1)


GATES = {
    "nskip": lambda p: NSkip(2),
    "fsa": lambda p: FSA(0.5).calibrate(torch.linspace(0.0, 3.0, 11)),
    "cb": lambda p: CB(1.5),
    "fut": lambda p: FUT(20.0, 2, planner=p),
    "bicho": lambda p: BICHO(5.0, 3, planner=p),
    "fut_model": lambda p: FUT(20.0, 2, planner=p, scale="model", window="shrinking", direction="reverse"),
    "bicho_paper": lambda p: BICHO(5.0, 3, planner=p, align="plan_start", window="shrinking", reduce="mean",
                                   floor="relative", var_floor=1e-3),
    "gap": lambda p: ReturnGap(0.5, H, planner=p),
    "gap_state": lambda p: ReturnGap(0.5, 3, planner=p, reference="planned_state", reduce="mean"),
    "spread": lambda p: Spread(1.2),
    "spread_model": lambda p: Spread(0.8, uncertainty="model"),
    "spread_epistemic": lambda p: Spread(0.6, uncertainty="epistemic"),
    "fsa_max_age": lambda p: MaxAge(FSA(0.5).calibrate(torch.linspace(0.0, 3.0, 11)), 4),
    "nskip_warm": lambda p: Warmup(NSkip(2), 0),
    "spread_probed": lambda p: Probe(Spread(1.2), {"cb": CB(1.5), "fut": FUT(20.0, 2, planner=p)}),
    "fut_budget": lambda p: Budget(FUT(20.0, 2, planner=p), 0.3),
    "spread_budget_capped": lambda p: Budget(MaxAge(Spread(1.2), 4), 0.3),
}
"""Every gate and every combinator: each must keep the contract below."""


# ------------------------------------------------------------------ contract
@pytest.mark.parametrize("name", sorted(GATES))
class TestContract:
    @pytest.mark.parametrize("batch", [(), (1,), (3,)])
    def test_shapes(self, name, batch, planner):
        td = GATES[name](planner)(make_td(batch, steps=[1] * max(1, int(np.prod(batch)))))
        assert td[K.GATE_REPLAN].shape == (*batch, 1) and td[K.GATE_REPLAN].dtype == torch.bool
        assert td[K.GATE_SCORE].shape == (*batch, 1) and td[K.GATE_SCORE].is_floating_point()
        assert not torch.isnan(td[K.GATE_SCORE]).any()

    def test_forced_on_reset(self, name, planner):
        td = GATES[name](planner)(make_td((3,), steps=[0, 1, 2], is_init=[True, True, True]))
        assert td[K.GATE_REPLAN].all() and torch.isnan(td[K.GATE_SCORE]).all()

    def test_forced_when_plan_used_up(self, name, planner):
        td = GATES[name](planner)(make_td((2,), steps=[H - 1, H + 3]))
        assert td[K.GATE_REPLAN].all() and torch.isnan(td[K.GATE_SCORE]).all()

    def test_forced_without_plan(self, name, planner):
        td = make_td((2,)).exclude(K.PLAN_ACTION, K.PLAN_STEP)
        td = GATES[name](planner)(td)
        assert td[K.GATE_REPLAN].all() and torch.isnan(td[K.GATE_SCORE]).all()

    def test_rows_independent(self, name, planner):
        gate = GATES[name](planner)
        steps = [0, 3, H - 1, 1, 4, 2]
        init = [False, False, False, True, False, False]
        full = gate(make_td((6,), steps=steps, is_init=init))
        assert full[K.GATE_REPLAN][2] and full[K.GATE_REPLAN][3]
        for i in range(6):
            alone = GATES[name](planner)(make_td((6,), steps=steps, is_init=init)[i:i + 1])
            assert torch.equal(alone[K.GATE_REPLAN][0], full[K.GATE_REPLAN][i])
            torch.testing.assert_close(alone[K.GATE_SCORE][0], full[K.GATE_SCORE][i],
                                       rtol=1e-4, atol=1e-4, equal_nan=True)

    def test_on_the_planners_own_output(self, name, planner):
        """The gate reads what the planner (CEM or iCEM) writes, a few steps into its plan."""
        td = planner(TensorDict({K.OBSERVATION: torch.randn(3, O), K.IS_INIT: torch.zeros(3, 1, dtype=torch.bool)},
                                [3]))
        td.set(K.PLAN_STEP, torch.tensor([[0], [1], [2]]))
        td.set(K.OBSERVATION, td.get(K.PLAN_OBS_LOC)[torch.arange(3), td.get(K.PLAN_STEP).squeeze(-1)])
        out = GATES[name](planner)(td)
        assert out[K.GATE_REPLAN].shape == (3, 1) and out[K.GATE_SCORE].shape == (3, 1)
        assert not torch.isnan(out[K.GATE_SCORE]).any()

    def test_keys_renamable(self, name, planner):
        renames = {
            "observation": "obs", "is_init": "reset", "plan_action": ("p", "a"),
            "plan_step": ("p", "i"), "obs_loc": ("p", "mu"), "obs_scale": ("p", "sd"),
            "obs_epistemic": ("p", "esd"), "obs_model_scale": ("p", "msd"), "reward_loc": ("p", "rmu"),
            "reward_scale": ("p", "rsd"),
            "replan": ("g", "r"), "score": ("g", "s"),
        }
        td = make_td((3,), steps=[0, 1, 2])
        ref = GATES[name](planner)(td.clone())
        moved = TensorDict({}, [3])
        for key_name, new in renames.items():
            if key_name not in ("replan", "score"):
                moved.set(new, td.get(GATES_KEYS[key_name]))
        out = GATES[name](planner).set_keys(**renames)(moved)
        assert torch.equal(out["g", "r"], ref[K.GATE_REPLAN])
        torch.testing.assert_close(out["g", "s"], ref[K.GATE_SCORE], rtol=1e-4, atol=1e-4)


GATES_KEYS = {
    "observation": K.OBSERVATION, "is_init": K.IS_INIT, "plan_action": K.PLAN_ACTION,
    "plan_step": K.PLAN_STEP, "obs_loc": K.PLAN_OBS_LOC, "obs_scale": K.PLAN_OBS_SCALE,
    "obs_epistemic": K.PLAN_OBS_EPISTEMIC, "obs_model_scale": K.PLAN_OBS_MODEL_SCALE,
    "reward_loc": K.PLAN_REWARD_LOC, "reward_scale": K.PLAN_REWARD_SCALE,
}


@pytest.mark.parametrize("name", ["fsa", "cb", "fut", "bicho", "fut_model", "gap", "gap_state"])
def test_missing_required_entry_names_the_key(name, planner):
    gate = GATES[name](planner)
    missing = GATES_KEYS[gate.required[-1]]
    with pytest.raises(KeyError, match=re.escape(repr(missing))):
        gate(make_td((2,), steps=[0, 1]).exclude(missing))


def test_missing_entry_ignored_when_every_row_is_forced(planner):
    td = make_td((2,), steps=[0, 1], is_init=[True, True]).exclude(K.PLAN_OBS_SCALE)
    assert FUT(1.0, 2, planner=planner)(td)[K.GATE_REPLAN].all()


def test_wrong_shapes_are_named():
    td = make_td((2,), steps=[0, 1])
    td.set(K.PLAN_OBS_LOC, torch.zeros(2, H + 1, O))
    with pytest.raises(ValueError, match="obs"):
        CB(1.0)(td)
    td = make_td((2,), steps=[0, 1])
    td.set(K.PLAN_OBS_LOC, torch.zeros(2, H, O + 1))
    with pytest.raises(ValueError, match="state dims"):
        CB(1.0)(td)
    with pytest.raises(ValueError, match="is_init"):
        CB(1.0)(make_td((2,), steps=[0, 1]).set(K.IS_INIT, torch.zeros(2, 2, dtype=torch.bool)))


def test_trust_output_shape_is_checked():
    class Bad(ReplanGate):
        def trust(self, td, step):
            return torch.ones(1, dtype=torch.bool), torch.zeros(1)

    with pytest.raises(ValueError, match="two \\[3\\] tensors"):
        Bad()(make_td((3,), steps=[0, 1, 2]))


def test_unknown_key_name():
    with pytest.raises(KeyError, match="unknown key name 'obs'"):
        CB(1.0).set_keys(obs="x")


def test_trust_sees_only_evaluated_rows():
    seen = []

    class Spy(ReplanGate):
        required = ("observation",)

        def trust(self, td, step):
            seen.append((td.batch_size, step.tolist()))
            return torch.ones_like(step, dtype=torch.bool), step.float()

    td = Spy()(make_td((2, 3), steps=[[0, 1, H - 1], [2, 0, 3]], is_init=[[False] * 3, [False, True, False]]))
    assert seen == [(torch.Size([4]), [1, 2, 3, 4])]
    assert td[K.GATE_REPLAN].squeeze(-1).tolist() == [[False, False, True], [False, True, False]]


@pytest.mark.parametrize("max_age", [1, 3, H])
def test_max_age_forces_a_replan_after_that_many_steps_and_trust_sees_only_younger_plans(max_age):
    seen = []

    class Trusting(ReplanGate):
        def trust(self, td, step):
            seen.extend(step.tolist())
            return torch.ones_like(step, dtype=torch.bool), step.float()

    steps = list(range(H))  # stored step k: the plan has been followed for k + 1 steps
    td = Trusting().with_max_age(max_age)(make_td((H,), steps=steps))
    assert td[K.GATE_REPLAN].squeeze(-1).tolist() == [k + 1 >= max_age for k in steps]
    assert seen == [k + 1 for k in steps if k + 1 < max_age]
    gate = make_gate(f"fsa:c=0.9,max_age={max_age}")
    assert gate.max_age == max_age and make_gate("fsa:c=0.9").max_age is None
    for bad in (0, 2.5, "x", True):
        with pytest.raises(ValueError, match=r"gate spec 'nskip:n=3,max_age=.*max_age must be None or an integer"):
            make_gate(f"nskip:n=3,max_age={bad}")


# ----------------------------------------------------------- hand-computed
def test_nskip_trusts_up_to_n():
    td = NSkip(2)(make_td((5,), steps=[0, 1, 2, 3, 4]))
    assert td[K.GATE_REPLAN].squeeze(-1).tolist() == [False, False, True, True, True]
    assert td[K.GATE_SCORE].squeeze(-1).tolist() == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert NSkip(0)(make_td((2,), steps=[0, 1]))[K.GATE_REPLAN].all()


@pytest.mark.parametrize("uncertainty, key", [("total", K.PLAN_OBS_SCALE), ("epistemic", K.PLAN_OBS_EPISTEMIC),
                                              ("model", K.PLAN_OBS_MODEL_SCALE)])
def test_spread_fixes_each_plans_length_when_it_is_planned(uncertainty, key):
    """Trust while ||std|| of the state the next action leads to is <= tau; the observation is never read."""
    norms = torch.tensor([0.1, 0.2, 0.4, 0.3, 0.9, 1.0])  # per plan step; 0.3 after 0.4: not monotone
    scale = (norms / math.sqrt(2)).reshape(1, H, 1).expand(H, H, O).clone()
    td = TensorDict({K.PLAN_ACTION: torch.zeros(H, H, A), key: scale, K.PLAN_STEP: torch.arange(H).reshape(H, 1) - 1,
                     K.OBSERVATION: torch.full((H, O), float("nan"))}, [H])
    out = Spread(0.35, uncertainty=uncertainty)(td)
    # candidate index 1..H-1 (row 0 has no plan: step -1): replan at the first index whose spread exceeds 0.35
    assert out[K.GATE_REPLAN].squeeze(-1).tolist() == [True, False, True, False, True, True]
    torch.testing.assert_close(out[K.GATE_SCORE].squeeze(-1)[1:], norms[1:], rtol=1e-5, atol=1e-6)
    assert torch.isnan(out[K.GATE_SCORE][0]).all()
    with pytest.raises(ValueError, match="uncertainty must be one of"):
        Spread(0.35, uncertainty="mixture")
    assert make_gate("spread:tau=0.35,uncertainty=epistemic").used_key_names[-1] == "obs_epistemic"


def test_cb_bound_hit_exactly():
    td = make_td((4,), steps=[1, 1, 1, 1])
    loc = torch.tensor([0.25, -1.0])
    scale = torch.tensor([0.5, 0.25])
    td[K.PLAN_OBS_LOC][:, 1] = loc
    td[K.PLAN_OBS_SCALE][:, 1] = scale
    c = 2.0
    td[K.OBSERVATION] = torch.stack([
        loc + c * scale,                                   # upper bound hit in both dims
        loc - c * scale,                                   # lower bound hit in both dims
        loc + torch.tensor([c * 0.5 + 1e-3, 0.0]),         # just outside in dim 0
        loc,
    ])
    out = CB(c)(td)
    assert out[K.GATE_REPLAN].squeeze(-1).tolist() == [False, False, True, False]
    torch.testing.assert_close(out[K.GATE_SCORE].squeeze(-1), torch.tensor([2.0, 2.0, 2.002, 0.0]))


def test_cb_zero_scale():
    td = make_td((2,), steps=[0, 0])
    td[K.PLAN_OBS_SCALE][:, 0] = 0.0
    td[K.PLAN_OBS_LOC][:, 0] = 0.0
    td[K.OBSERVATION] = torch.tensor([[0.0, 0.0], [0.0, 1e-3]])
    out = CB(5.0)(td)
    assert out[K.GATE_REPLAN].squeeze(-1).tolist() == [False, True]
    assert out[K.GATE_SCORE].squeeze(-1).tolist() == [0.0, math.inf]


@pytest.mark.parametrize("c", [0.1, 0.37, 0.5, 0.9, 1.0])
def test_fsa_percentile_matches_numpy(c):
    errors = torch.rand(101, generator=torch.Generator().manual_seed(1)) * 2
    gate = FSA(c).calibrate(errors)
    thr = np.percentile(errors.numpy(), 100 * c)
    assert gate.error_threshold == pytest.approx(thr, rel=1e-5)
    td = make_td((3,), steps=[1, 2, 3])
    td[K.PLAN_OBS_LOC][:] = 0.0
    td[K.OBSERVATION] = torch.tensor([[thr * 0.999, 0.0], [thr * 1.001, 0.0], [0.0, thr * 0.6]])
    out = gate(td)
    assert out[K.GATE_REPLAN].squeeze(-1).tolist() == [False, True, False]
    torch.testing.assert_close(out[K.GATE_SCORE].squeeze(-1),
                               torch.tensor([thr * 0.999, thr * 1.001, thr * 0.6], dtype=torch.float32))


def test_fsa_error_is_euclidean_at_the_executed_step():
    gate = FSA(1.0).calibrate(torch.tensor([5.0]))
    td = make_td((1,), steps=[2])
    td[K.PLAN_OBS_LOC][0, 2] = torch.tensor([1.0, 1.0])
    td[K.OBSERVATION] = torch.tensor([[4.0, 5.0]])
    assert gate(td)[K.GATE_SCORE].item() == pytest.approx(5.0)
    assert not gate(td)[K.GATE_REPLAN].item()


def test_fsa_gaussian_rule():
    errors = torch.tensor([1.0, 2.0, 3.0, 4.0])
    gate = FSA(1.5, rule="gaussian").calibrate(errors)
    mu, sd = 2.5, np.std([1.0, 2.0, 3.0, 4.0])
    assert gate.error_threshold == pytest.approx(mu + 1.5 * sd)
    assert gate.threshold_from_score(mu + 0.5 * sd) == pytest.approx(0.5)
    assert gate.threshold_from_score(0.0) == 0.0


def test_fsa_threshold_from_score_round_trips():
    errors = torch.rand(50, generator=torch.Generator().manual_seed(3))
    for e in (0.2, 0.5, 0.77):
        c = FSA(0.5).calibrate(errors).threshold_from_score(e)
        assert FSA(c).calibrate(errors).error_threshold == pytest.approx(e, rel=1e-5)
    gate = FSA(0.5).calibrate(errors)
    assert gate.threshold_from_score(10.0) == 1.0
    assert 0.0 < gate.threshold_from_score(-1.0) < 1e-6


def test_fsa_window_appends_step0_errors_only():
    gate = FSA(1.0, window=4).calibrate(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    assert gate.errors.tolist() == [3.0, 4.0, 5.0, 6.0]
    td = make_td((3,), steps=[0, 1, 0])
    td[K.PLAN_OBS_LOC][:] = 0.0
    td[K.OBSERVATION] = torch.tensor([[0.5, 0.0], [7.0, 0.0], [10.0, 0.0]])
    out = gate(td)
    assert out[K.GATE_REPLAN].squeeze(-1).tolist() == [False, True, True]
    assert gate.errors.tolist() == [5.0, 6.0, 0.5, 10.0]
    assert gate.error_threshold == 10.0


def test_fsa_state_dict_round_trip():
    calibrated = FSA(0.5).calibrate(torch.tensor([0.3, 0.1, 0.2]))
    fresh = FSA(0.5)
    fresh.load_state_dict(calibrated.state_dict())
    assert fresh.errors.tolist() == pytest.approx([0.3, 0.1, 0.2])
    assert fresh.error_threshold == pytest.approx(0.2)


def test_fsa_calibrate_from_model_and_rollout():
    model = constant_model()
    obs = torch.randn(5, O)
    nxt = obs + DELTA + torch.tensor([3.0, 4.0])
    errors = FSA(0.5).calibrate_from_model(model, obs, torch.zeros(5, A), nxt).errors
    torch.testing.assert_close(errors, torch.full((5,), 5.0))
    td = make_td((2, 3), steps=[[0, 1, 0], [2, 0, 3]])
    td["next", K.OBSERVATION] = td[K.PLAN_OBS_LOC][..., 0, :] + torch.tensor([0.6, 0.8])
    gate = FSA(0.5)
    torch.testing.assert_close(gate.step0_errors(td), torch.ones(3))
    assert gate.calibrate_from_rollout(td).errors.numel() == 3
    with pytest.raises(KeyError, match="next"):
        gate.step0_errors(td.exclude("next"))


def test_closed_form_kl():
    g = torch.Generator().manual_seed(0)
    p_loc, q_loc = torch.randn(10, generator=g), torch.randn(10, generator=g)
    p_var, q_var = torch.rand(10, generator=g) + 0.1, torch.rand(10, generator=g) + 0.1
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(p_loc, p_var.sqrt()),
                                            torch.distributions.Normal(q_loc, q_var.sqrt()))
    torch.testing.assert_close(gaussian_kl(p_loc, p_var, q_loc, q_var), ref)
    assert gaussian_kl(q_loc, q_var, q_loc, q_var).abs().max() < 1e-6


def fut_fixture(steps):
    """Three rows at plan steps ``steps`` with hand-set plan statistics and a known re-projection."""
    td = make_td((len(steps),), steps=steps, seed=7)
    cand = [s + 1 for s in steps]
    return td, cand


@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
def test_fut_against_hand_computed_kl(planner, reduce):
    td, cand = fut_fixture([1, 3, 4])
    la = 3
    out = FUT(1e9, la, planner=planner, reduce=reduce, scale="mixture")(td.clone())
    obs = td[K.OBSERVATION].numpy()
    for row, i in enumerate(cand):
        L = min(la, H - i)
        kls = []
        for j in range(L):
            p_loc = obs[row] + (j + 1) * DELTA.numpy()
            q_loc = td[K.PLAN_OBS_LOC][row, i + j].numpy()
            q_scale = td[K.PLAN_OBS_SCALE][row, i + j].numpy()
            kls.append(expected_kl(p_loc, TINY_VAR, q_loc, q_scale).sum())
        want = {"sum": np.sum, "mean": np.mean, "max": np.max}[reduce](kls)
        assert out[K.GATE_SCORE][row].item() == pytest.approx(want, rel=1e-3)
    assert not out[K.GATE_REPLAN].any()
    beta = float(out[K.GATE_SCORE][1])
    strict = FUT(beta, la, planner=planner, reduce=reduce, scale="mixture")(td.clone())
    assert strict[K.GATE_REPLAN][1].item()


@pytest.mark.parametrize("scale, key", [("model", K.PLAN_OBS_MODEL_SCALE), ("mixture", K.PLAN_OBS_SCALE)])
def test_fut_trusts_its_own_prediction(planner, scale, key):
    td, cand = fut_fixture([0, 2])
    obs = td[K.OBSERVATION]
    for row, i in enumerate(cand):
        td[K.PLAN_OBS_LOC][row, i:] = obs[row] + DELTA * torch.arange(1, H - i + 1).unsqueeze(-1)
        td[key][row] = 0.0
    out = FUT(0.01, 4, planner=planner, scale=scale)(td)
    assert not out[K.GATE_REPLAN].any()
    assert out[K.GATE_SCORE].abs().max() < 1e-3


@pytest.mark.parametrize("align", ["time", "plan_start"])
def test_bicho_against_hand_computed_kl(planner, align):
    td, cand = fut_fixture([0, 2, 4])
    la = 2
    out = BICHO(1e9, la, planner=planner, align=align)(td.clone())
    obs = td[K.OBSERVATION].numpy()
    for row, i in enumerate(cand):
        L = min(la, H - i)
        total = 0.0
        for j in range(L):
            p_loc = (obs[row] + (j + 1) * DELTA.numpy()).sum()
            ref = i + j if align == "time" else j
            q_loc = td[K.PLAN_REWARD_LOC][row, ref, 0].item()
            q_scale = td[K.PLAN_REWARD_SCALE][row, ref, 0].item()
            total += expected_kl(p_loc, 0.0, q_loc, q_scale)
        assert out[K.GATE_SCORE][row].item() == pytest.approx(total, rel=1e-3)


def _window(i, la, window):
    """The reference window length at candidate index ``i``."""
    if window == "remaining":
        return min(la, H - i)
    return max(1, min(H - i, la - (i - 1)))


@pytest.mark.parametrize("window", ["remaining", "shrinking"])
@pytest.mark.parametrize("direction", ["forward", "reverse"])
@pytest.mark.parametrize("floor", ["absolute", "relative"])
@pytest.mark.parametrize("scale", ["mixture", "model"])
def test_fut_options_against_hand_computed_kl(planner, window, direction, floor, scale):
    td, cand = fut_fixture([0, 1, 3])
    la, var_floor = 3, 1e-2
    gate = FUT(1e9, la, planner=planner, window=window, direction=direction, floor=floor,
               var_floor=var_floor, scale=scale, reduce="sum")
    out = gate(td.clone())
    obs = td[K.OBSERVATION].numpy()
    scale_key = K.PLAN_OBS_SCALE if scale == "mixture" else K.PLAN_OBS_MODEL_SCALE
    plan_scale = td[scale_key].numpy()
    for row, i in enumerate(cand):
        fl = var_floor if floor == "absolute" else var_floor * (plan_scale[row] ** 2).mean(0)
        total = 0.0
        for j in range(_window(i, la, window)):
            p_loc, p_var = obs[row] + (j + 1) * DELTA.numpy(), TINY_VAR + fl
            q_loc, q_var = td[K.PLAN_OBS_LOC][row, i + j].numpy(), plan_scale[row, i + j] ** 2 + fl
            if direction == "forward":
                kl = 0.5 * (np.log(q_var / p_var) + (p_var + (p_loc - q_loc) ** 2) / q_var - 1)
            else:
                kl = 0.5 * (np.log(p_var / q_var) + (q_var + (p_loc - q_loc) ** 2) / p_var - 1)
            total += kl.sum()
        assert out[K.GATE_SCORE][row].item() == pytest.approx(total, rel=1e-3)


def test_shrinking_window_follows_the_paper():
    gate = FUT(1.0, 4, window="shrinking")
    steps = torch.arange(1, H)
    # paper: L = min(H, LA - i') with plan age i' = step - 1, at least one step, never past the plan
    assert gate.window_length(steps, H).tolist() == [4, 3, 2, 1, 1]
    assert FUT(1.0, 4).window_length(steps, H).tolist() == [4, 4, 3, 2, 1]


@pytest.mark.parametrize("align", ["time", "plan_start"])
@pytest.mark.parametrize("reduce", ["sum", "mean", "max"])
@pytest.mark.parametrize("two_sided", [False, True])
def test_return_gap_against_hand_computed_shortfall(planner, align, reduce, two_sided):
    td, cand = fut_fixture([0, 2, 4])
    la = 3
    out = ReturnGap(1e9, la, planner=planner, align=align, reduce=reduce, two_sided=two_sided)(td.clone())
    obs = td[K.OBSERVATION].numpy()
    for row, i in enumerate(cand):
        gaps = []
        for j in range(min(la, H - i)):
            projected = (obs[row] + (j + 1) * DELTA.numpy()).sum()  # sum_reward of the re-projected state
            ref = i + j if align == "time" else j
            gap = td[K.PLAN_REWARD_LOC][row, ref, 0].item() - projected
            gaps.append(abs(gap) if two_sided else gap)
        want = {"sum": np.sum, "mean": np.mean, "max": np.max}[reduce](gaps)
        assert out[K.GATE_SCORE][row].item() == pytest.approx(want, rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("window", ["remaining", "shrinking"])
def test_return_gap_from_the_planned_state(planner, window):
    td, cand = fut_fixture([0, 2, 3])
    la = 3
    gate = ReturnGap(1e9, la, planner=planner, reference="planned_state", window=window)
    out = gate(td.clone())
    obs, planned = td[K.OBSERVATION].numpy(), td[K.PLAN_OBS_LOC].numpy()
    for row, i in enumerate(cand):
        # both projections add DELTA per step, so each step's gap is the start states' reward difference
        want = _window(i, la, window) * (planned[row, i - 1].sum() - obs[row].sum())
        assert out[K.GATE_SCORE][row].item() == pytest.approx(want, rel=1e-4, abs=1e-5)
    assert gate.counters["model_rows"] == 2 * planner.particles * 3 * max(_window(i, la, window) for i in cand)


def test_return_gap_keeps_a_plan_that_does_better_than_promised(planner):
    td, cand = fut_fixture([1])
    td[K.PLAN_REWARD_LOC][:] = -100.0  # the plan promised far less than the re-projection finds
    out = ReturnGap(1e-9, H, planner=planner)(td)
    assert not out[K.GATE_REPLAN].any() and out[K.GATE_SCORE].item() < 0


def test_make_gate_takes_the_base_class_options(planner):
    gate = make_gate("fut:beta=2,lookahead=3,window=shrinking,direction=reverse,floor=relative,scale=model")
    assert (gate.window, gate.direction, gate.floor, gate.scale) == ("shrinking", "reverse", "relative", "model")
    assert make_gate("gap:beta=0.5,lookahead=25,reduce=mean").reduce == "mean"
    with pytest.raises(TypeError, match="window"):
        make_gate("bicho:beta=1,lookahead=2,scale=model")  # lists what BICHO takes


def test_projection_counts_model_rows(planner):
    gate = FUT(1.0, 3, planner=planner)
    gate(make_td((3,), steps=[0, 3, H - 1]))
    assert gate.counters["model_rows"] == 2 * planner.particles * 3
    assert gate.counters["flops"] == gate.counters["model_rows"] * planner.model.flops_per_row
    assert gate.counters["evaluated"] == 2 and gate.counters["rows"] == 3
    gate.reset_counters()
    assert gate.counters["flops"] == 0 == gate.counters["model_rows"]


def test_projection_uses_custom_particles(planner):
    gate = FUT(1.0, 2, planner=planner, particles=6)
    gate(make_td((1,), steps=[0]))
    assert gate.counters["model_rows"] == 6 * 2


def test_threshold_for_rate():
    scores = torch.tensor([1.0, 2.0, 3.0, 4.0, float("nan")])
    assert threshold_for_rate(scores, 1, 5, 0.6, strict=False) == 2.0
    assert threshold_for_rate(scores, 1, 5, 0.6, strict=True) == math.nextafter(2.0, math.inf)
    assert threshold_for_rate(scores, 1, 5, 0.2, strict=False) == 4.0
    assert threshold_for_rate(scores, 1, 5, 1.0, strict=True) == 1.0



def test_pooled_threshold_fits_a_monotone_rate_curve_before_choosing():
    # FSA's measured points on Cartpole: a failing swing-up (c 0.9923) replans as
    # rarely as the working 0.9664 but one later point (0.9764) reads lower still
    points = [(0.9214, 0.206), (0.9664, 0.150), (0.9764, 0.119), (0.9768, 0.1675), (0.9923, 0.126)]
    assert pooled_threshold(points, 0.15) == (0.9664, 0.150)
    fitted = dict(pooled_threshold(points, t) for t in (0.206, 0.126))
    assert fitted == {0.9214: 0.206, 0.9923: 0.126}
    assert pooled_threshold([(2.0, 0.3), (1.0, 0.3)], 0.3) == (1.0, 0.3)  # a tie: the stricter
    assert pooled_threshold([(1.0, 0.1), (2.0, 0.3)], 0.2) == (1.0, 0.2)  # out of order: pooled
    with pytest.raises(ValueError, match="no"):
        pooled_threshold([], 0.1)

# --------------------------------------------------------------- bad input
@pytest.mark.parametrize("build, match", [
    (lambda: NSkip(-1), "n must be an integer >= 0"),
    (lambda: NSkip(1.5), "n must be an integer >= 0"),
    (lambda: CB(-0.5), "c must be >= 0"),
    (lambda: CB(float("nan")), "c must be >= 0"),
    (lambda: FSA(-0.1), "c must be >= 0"),
    (lambda: FSA(1.5), "quantile level in \\(0, 1\\]"),
    (lambda: FSA(0.0), "quantile level in \\(0, 1\\]"),
    (lambda: FSA(0.5, rule="normal"), "rule must be one of"),
    (lambda: FSA(0.5, window=0), "window"),
    (lambda: FUT(-1.0, 2), "beta must be >= 0"),
    (lambda: FUT(1.0, 0), "lookahead must be an integer >= 1"),
    (lambda: BICHO(-1.0, 2), "beta must be >= 0"),
    (lambda: BICHO(1.0, 0), "lookahead must be an integer >= 1"),
    (lambda: FUT(1.0, 2, reduce="avg"), "reduce must be one of"),
    (lambda: BICHO(1.0, 2, align="start"), "align must be one of"),
    (lambda: FUT(1.0, 2, var_floor=0.0), "var_floor"),
    (lambda: FUT(1.0, 2, window="paper"), "window must be one of"),
    (lambda: FUT(1.0, 2, direction="both"), "direction must be one of"),
    (lambda: BICHO(1.0, 2, floor="rel"), "floor must be one of"),
    (lambda: FUT(1.0, 2, scale="member"), "scale must be one of"),
    (lambda: ReturnGap(-0.1, 2), "beta must be >= 0"),
    (lambda: ReturnGap(0.1, 2, reference="state"), "reference must be one of"),
    (lambda: ReturnGap(0.1, 2, two_sided=1), "two_sided must be True or False"),
])
def test_bad_hyper_parameters(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_fsa_before_calibration():
    with pytest.raises(RuntimeError, match="FSA has no error distribution"):
        FSA(0.5)(make_td((2,), steps=[0, 1]))
    with pytest.raises(ValueError, match="no errors"):
        FSA(0.5).calibrate(torch.zeros(0))
    with pytest.raises(ValueError, match="finite"):
        FSA(0.5).calibrate(torch.tensor([1.0, float("nan")]))


def test_fut_without_planner():
    with pytest.raises(RuntimeError, match="not bound to a planner"):
        FUT(1.0, 2)(make_td((1,), steps=[0]))
    with pytest.raises(TypeError, match="CEMPlanner-like"):
        FUT(1.0, 2, planner=object())


def test_projection_particles_must_divide(planner):
    model = constant_model(ensemble_size=2)
    env = EnsembleModelEnv(model, sum_reward, -torch.ones(A), torch.ones(A), particles=2)
    p2 = CEMPlanner(env, planning_horizon=H, population=8, elites=2, iterations=1)
    with pytest.raises(ValueError, match="multiple of the ensemble size"):
        BICHO(1.0, 2, planner=p2, particles=3)


# --------------------------------------------------------------------- docs
def test_docs_examples_run():
    text = (Path(__file__).resolve().parents[1] / "docs" / "gates.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "docs/gates.md", "exec"), namespace)


def test_calibration_secant_step():
    from torchrl_aui.experiments.calibration import _secant

    # rate falls by 0.21 per doubling: reaching 0.25 from 0.35 needs 2 * 2 ** (0.10 / 0.21)
    assert _secant([(1.0, 0.56), (2.0, 0.35)], 0.25, 2.3) == pytest.approx(2.0 * 2 ** (0.10 / 0.21))
    assert _secant([(1.0, 0.30), (2.0, 0.35)], 0.25, 2.3) == 2.3  # noisy inversion: keep the proposal
    assert _secant([(1.0, 0.9), (1.1, 0.89)], 0.1, 1.2) == pytest.approx(4.4)  # capped at a factor 4
    assert _secant([(1.0, 0.56)], 0.25, 1.7) == 1.7
