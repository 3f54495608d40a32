"""GatedPlanner: partial replanning, rollouts, collectors, counters, calibration."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, SerialEnv, TransformedEnv

from torchrl_aui import keys as K
from torchrl_aui import make_env
from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GATE_REFRESH, GATE_STEPS, GatedPlanner
from torchrl_aui.experiments import calibrate_threshold
from torchrl_aui.gates import CB, FSA, FUT, NSkip, ReplanGate
from torchrl_aui.gates.calibrate import pooled_threshold
from torchrl_aui.planners.icem import PLAN_ELITES
from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv, ICEMPlanner
from torchrl_aui.tasks import get_task

torch.set_num_threads(1)

O, A, H = 2, 1, 5


class ToyEnv(EnvBase):
    """Batched 2-D env: ``next = obs + noise[b] * N(0, I)``; row ``b`` ends every ``lengths[b]`` steps."""

    def __init__(self, noise=(0.0, 10.0), lengths=(7, 11)):
        super().__init__(batch_size=torch.Size([len(noise)]))
        B = len(noise)
        self.noise = torch.tensor(noise).unsqueeze(-1)
        self.lengths = torch.tensor(lengths).unsqueeze(-1)
        self.observation_spec = Composite(
            observation=Unbounded((B, O)), t=Unbounded((B, 1), dtype=torch.int64), shape=(B,)
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(B, A))
        self.reward_spec = Unbounded((B, 1))

    def _reset(self, td):
        B = self.batch_size[0]
        done = torch.zeros(B, 1, dtype=torch.bool)
        return TensorDict({"observation": torch.zeros(B, O), "t": torch.zeros(B, 1, dtype=torch.int64),
                           "done": done, "terminated": done.clone()}, self.batch_size)

    def _step(self, td):
        obs = td["observation"] + self.noise * torch.randn_like(td["observation"])
        t = td["t"] + 1
        done = (t % self.lengths) == 0
        return TensorDict({"observation": obs, "t": t, "reward": -obs.square().sum(-1, keepdim=True),
                           "done": done, "terminated": done.clone()}, self.batch_size)

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def still_model():
    """Predicts ``next = obs`` with variance ~exp(-30)."""
    model = ProbabilisticEnsemble(O, A, ensemble_size=1, hidden=8, num_layers=1)
    with torch.no_grad():
        for w in model.weights:
            w.zero_()
        for b in model.biases:
            b.zero_()
        model.max_logvar.fill_(-30.0)
        model.min_logvar.fill_(-40.0)
    return model


PLANNERS = {"cem": CEMPlanner, "icem": ICEMPlanner}
both_planners = pytest.mark.parametrize("kind", sorted(PLANNERS))


def tiny_planner(model=None, horizon=H, particles=2, kind="cem"):
    model = model if model is not None else ProbabilisticEnsemble(O, A, ensemble_size=2, hidden=8, num_layers=1)
    env = EnsembleModelEnv(model, lambda o, a, n: -n.square().sum(-1), -torch.ones(A), torch.ones(A),
                           particles=particles)
    return PLANNERS[kind](env, planning_horizon=horizon, population=8, elites=2, iterations=1)


def replans(td):
    return td[K.GATE_REPLAN].squeeze(-1)


# ------------------------------------------------------------------ N-Skip
@pytest.mark.parametrize("n", [0, 1, 3, 7])
@both_planners
def test_nskip_replans_every_n_plus_one_steps(n, kind):
    gp = GatedPlanner(tiny_planner(kind=kind), NSkip(n))
    env = gp.prepare_env(ToyEnv(noise=(0.1, 0.1), lengths=(1000, 1000)))
    td = env.rollout(17, gp)
    period = min(n + 1, H)
    t = torch.arange(17)
    want = (t % period == 0).expand(2, 17)
    assert torch.equal(replans(td), want)
    assert torch.equal(td[K.PLAN_STEP].squeeze(-1), (t % period).expand(2, 17))
    assert gp.counters["replans"] == int(want.sum()) and gp.counters["plan_calls"] == int(want[0].sum())


@both_planners
def test_nskip0_matches_plain_planner(kind):
    planner = tiny_planner(kind=kind)
    plain_env = TransformedEnv(ToyEnv(noise=(0.3, 0.3), lengths=(6, 1000)), InitTracker())
    plain_env.append_transform(planner.make_tensordict_primer())
    torch.manual_seed(0)
    plain = plain_env.rollout(12, planner, break_when_any_done=False)
    gp = GatedPlanner(planner, NSkip(0))
    env = gp.prepare_env(ToyEnv(noise=(0.3, 0.3), lengths=(6, 1000)))
    torch.manual_seed(0)
    gated = env.rollout(12, gp, break_when_any_done=False)
    assert torch.equal(plain["action"], gated["action"])
    assert torch.equal(plain[K.PLAN_ACTION], gated[K.PLAN_ACTION])
    assert replans(gated).all()


# -------------------------------------------------------------- collectors
@both_planners
def test_collector_rows_replan_independently(kind):
    torch.manual_seed(0)
    gate = FSA(0.9).calibrate(torch.linspace(0.0, 0.1, 50))
    gp = GatedPlanner(tiny_planner(still_model(), kind=kind), gate)
    env = gp.prepare_env(ToyEnv())
    collector = Collector(env, gp, frames_per_batch=40, total_frames=40)
    gp.reset_counters()
    batch = next(iter(collector))
    collector.shutdown()
    r, init, step = replans(batch), batch[K.IS_INIT].squeeze(-1), batch[K.PLAN_STEP].squeeze(-1)
    since = batch[GATE_STEPS].squeeze(-1)
    assert r[1].all()
    assert torch.equal(init[0].nonzero().squeeze(-1), torch.tensor([0, 7, 14]))
    assert torch.equal(init[1].nonzero().squeeze(-1), torch.tensor([0, 11]))
    assert torch.equal(r[0], init[0] | (since[0] == H))
    assert torch.equal(step[0, :7], torch.tensor([0, 1, 2, 3, 4, 0, 1]))
    assert torch.isnan(batch[K.GATE_SCORE].squeeze(-1)[init]).all()
    assert gp.counters["steps"] == 40 and gp.counters["replans"] == int(r.sum())
    assert gp.counters["forced"] == int((init | (since == H)).sum())
    assert gp.counters["plan_rows"] == int(r.sum())
    assert gp.counters["plan_calls"] == int(r.any(0).sum())


@both_planners
def test_trusted_rows_keep_their_plan(kind):
    gate = FSA(0.9).calibrate(torch.linspace(0.0, 0.1, 50))
    gp = GatedPlanner(tiny_planner(still_model(), kind=kind), gate)
    td = gp.prepare_env(ToyEnv(lengths=(1000, 1000))).rollout(4, gp)
    plan = td[K.PLAN_ACTION]
    assert torch.equal(plan[0, 1:4], plan[0, :1].expand(3, H, A))
    assert torch.equal(td["action"][0, :4], plan[0, 0, :4])
    assert not torch.equal(plan[1, 1], plan[1, 0])


def test_serial_cartpole_collector_with_fut():
    planner = make_planner("pets_cartpole", make_model_small(), population=8, elites=2,
                           iterations=1, particles=2, plan_horizon=4)
    gp = GatedPlanner(planner, FUT(50.0, 2))
    env = gp.prepare_env(SerialEnv(2, lambda: make_env("pets_cartpole")))
    collector = Collector(env, gp, frames_per_batch=16, total_frames=16)
    gp.reset_counters()
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (2, 8)
    assert replans(batch)[:, 0].all()
    assert batch[K.PLAN_OBS_SCALE].shape == (2, 8, 4, 4)
    assert gp.counters["steps"] == 16 and gp.counters["gate_model_rows"] > 0
    assert gp.counters["plan_model_rows"] > 0


# ------------------------------------------------------------ key contract
@both_planners
def test_planner_in_keys_declare_the_warm_start(kind):
    planner = tiny_planner(kind=kind)
    assert {"observation", K.IS_INIT, K.PLAN_ACTION, K.PLAN_STEP} <= set(planner.in_keys)
    assert set(planner.state_keys) <= set(planner.in_keys)
    assert all(K.DEFAULT_KEYS[name] == key for name, key in planner.keys.items())
    assert all(K.DEFAULT_KEYS[name] == key for name, key in FSA(0.9).keys.items())


@both_planners
def test_sequential_with_preprocessing_in_a_collector_with_renamed_keys(kind):
    from tensordict.nn import TensorDictModule, TensorDictSequential

    torch.manual_seed(0)
    gp = GatedPlanner(tiny_planner(still_model(), kind=kind), FSA(0.9).calibrate(torch.linspace(0.0, 0.1, 50)))
    renamed = {"observation": ("agent", "obs"), "plan_action": ("agent", "plan", "action"),
               "plan_step": ("agent", "plan", "step"), "obs_loc": ("agent", "plan", "obs", "loc"),
               "replan": ("agent", "replan"), "score": ("agent", "score"), "steps": ("agent", "steps")}
    if kind == "icem":
        renamed["plan_elites"] = ("agent", "plan", "elites")
    gp.set_keys(**renamed)
    assert {K.IS_INIT, renamed["plan_action"], renamed["plan_step"]} <= set(gp.planner.in_keys)
    double = TensorDictModule(lambda obs: 2 * obs, in_keys=["observation"], out_keys=[("agent", "obs")])
    policy = TensorDictSequential(double, gp)
    assert "observation" in policy.in_keys and ("agent", "obs") not in policy.in_keys
    env = gp.prepare_env(ToyEnv())
    collector = Collector(env, policy, frames_per_batch=40, total_frames=40)
    batch = next(iter(collector))
    collector.shutdown()
    written = set(batch.keys(True, True))
    assert K.PLAN_ACTION not in written and K.GATE_REPLAN not in written and K.PLAN_STEP not in written
    plan, step = batch[renamed["plan_action"]], batch[renamed["plan_step"]].squeeze(-1)
    assert plan.shape == (2, 20, H, A) and torch.equal(batch[("agent", "obs")], 2 * batch["observation"])
    r, init, since = (batch[renamed["replan"]].squeeze(-1), batch[K.IS_INIT].squeeze(-1),
                      batch[renamed["steps"]].squeeze(-1))
    assert r[1].all()
    assert torch.equal(r[0], init[0] | (since[0] == H))
    assert torch.equal(batch["action"], plan.gather(2, step[..., None, None].expand(2, 20, 1, A)).squeeze(2))


def make_model_small():
    task = get_task("pets_cartpole")
    return ProbabilisticEnsemble(task.obs_dim, task.action_dim, ensemble_size=2, hidden=8, num_layers=1,
                                 obs_preproc=task.obs_preproc)


# --------------------------------------------------------------- behaviour
@both_planners
def test_rollout_without_init_tracker_replans_first(kind):
    gp = GatedPlanner(tiny_planner(kind=kind), NSkip(2))
    env = TransformedEnv(ToyEnv(lengths=(1000, 1000)), gp.make_tensordict_primer())
    td = env.rollout(4, gp)
    assert replans(td)[:, 0].all() and not replans(td)[:, 1:3].any()


def test_gate_state_is_primed_and_reset_on_replan():
    class Count(ReplanGate):
        def primer_specs(self):
            return {("gate", "count"): Unbounded(shape=(1,))}

        def trust(self, td, step):
            count = td.get(("gate", "count")) + 1
            td.set(("gate", "count"), count)
            return count.squeeze(-1) < 3, count.squeeze(-1)

    gp = GatedPlanner(tiny_planner(), Count())
    env = gp.prepare_env(ToyEnv(lengths=(1000, 1000)))
    assert ("gate", "count") in env.reset().keys(True)
    td = env.rollout(8, gp)
    assert td["gate", "count"][0].squeeze(-1).tolist() == [0, 1, 2, 0, 1, 2, 0, 1]
    assert replans(td)[0].tolist() == [True, False, False, True, False, False, True, False]


def test_renamed_keys_end_to_end():
    gp = GatedPlanner(tiny_planner(), CB(1.0))
    gp.set_keys(plan_action=("mine", "a"), plan_step=("mine", "i"), obs_loc=("mine", "mu"),
                obs_scale=("mine", "sd"), replan=("g", "r"), score=("g", "s"), steps=("g", "n"))
    td = gp.prepare_env(ToyEnv()).rollout(3, gp)
    for key in [("mine", "a"), ("mine", "i"), ("g", "r"), ("g", "s"), ("g", "n")]:
        assert key in td.keys(True)
    assert K.PLAN_ACTION not in td.keys(True)


@both_planners
def test_batch_shapes(kind):
    gp = GatedPlanner(tiny_planner(kind=kind), NSkip(1))
    for batch in [(), (1,), (2, 3)]:
        td = TensorDict({"observation": torch.zeros(*batch, O)}, list(batch))
        for _ in range(3):
            td = gp(td)
        assert td["action"].shape == (*batch, A)
        assert td[K.GATE_REPLAN].shape == (*batch, 1) and td[GATE_STEPS].shape == (*batch, 1)


class ParityGate(ReplanGate):
    """Trusts rows whose first observation coordinate is positive."""

    required = ("observation",)

    def trust(self, td, step):
        x = td.get("observation")[:, 0]
        return x > 0, x


@both_planners
def test_partial_replan_with_2d_batch(kind):
    planner = tiny_planner(kind=kind)
    gp = GatedPlanner(planner, ParityGate())
    obs = torch.tensor([[1.0, -1.0, 2.0], [-3.0, 4.0, -5.0]]).unsqueeze(-1).expand(2, 3, O).contiguous()
    td = gp(TensorDict({"observation": obs}, [2, 3]))
    first = td.clone()
    gp.reset_counters()
    td = gp(td)
    keep = obs[..., 0] > 0
    assert torch.equal(td[K.GATE_REPLAN].squeeze(-1), ~keep)
    assert torch.equal(td[K.PLAN_STEP].squeeze(-1), keep.long())
    for key in (K.PLAN_ACTION, K.PLAN_OBS_LOC, K.PLAN_REWARD_SCALE):
        assert torch.equal(td[key][keep], first[key][keep])
        assert not torch.equal(td[key][~keep], first[key][~keep])
    assert torch.equal(td["action"][keep], first[K.PLAN_ACTION][keep][:, 1])
    assert torch.equal(td["action"][~keep], td[K.PLAN_ACTION][~keep][:, 0])
    assert gp.counters["plan_rows"] == 3 and gp.counters["plan_calls"] == 1


@both_planners
def test_a_sub_batch_replan_gets_the_planners_state_of_its_rows(kind):
    planner = tiny_planner(kind=kind)
    gp = GatedPlanner(planner, ParityGate())
    obs = torch.tensor([[1.0], [-1.0], [-2.0]]).expand(3, O).contiguous()
    td = gp(TensorDict({"observation": obs}, [3]))
    before = td.clone()
    seen = []
    forward = type(planner).forward
    planner.forward = lambda sub: seen.append(sub.clone()) or forward(planner, sub)
    gp(td)
    (sub,) = seen
    assert sub.batch_size == (2,)  # the two rows that replan
    for key in planner.state_keys:  # their plan, step and (iCEM) kept elites, not a cold start
        assert torch.equal(sub[key], before[key][1:]), key
    assert (PLAN_ELITES in planner.state_keys) == (kind == "icem")


def test_planner_sees_the_stored_step_when_replanning():
    seen = []

    class Spy(CEMPlanner):
        def _initial_mean(self, td, n):
            seen.append(td.get(self.keys["plan_step"]).squeeze(-1).tolist())
            return super()._initial_mean(td, n)

    model = ProbabilisticEnsemble(O, A, ensemble_size=2, hidden=8, num_layers=1)
    env = EnsembleModelEnv(model, lambda o, a, n: -n.square().sum(-1), -torch.ones(A), torch.ones(A),
                           particles=2)
    gp = GatedPlanner(Spy(env, planning_horizon=H, population=8, elites=2, iterations=1), NSkip(2))
    gp.prepare_env(ToyEnv(lengths=(1000, 1000))).rollout(7, gp)
    assert seen == [[H - 1, H - 1], [2, 2], [2, 2]]


def test_gate_bound_to_another_planner():
    with pytest.raises(ValueError, match="bound to another planner"):
        GatedPlanner(tiny_planner(), FUT(1.0, 2, planner=tiny_planner()))


@both_planners
def test_counters_split_plan_and_gate(kind):
    planner = tiny_planner(kind=kind)
    gp = GatedPlanner(planner, FUT(1e9, 2))
    td = TensorDict({"observation": torch.zeros(3, O)}, [3])
    planner.reset_counters()
    for _ in range(3):
        td = gp(td)
    c = gp.counters
    assert c["plan_calls"] == 1 and c["plan_rows"] == 3
    assert c["plan_model_rows"] == planner.counters["model_rows"]
    assert c["gate_model_rows"] == 2 * 3 * planner.particles * 2
    assert c["plan_flops"] == planner.counters["flops"] == c["plan_model_rows"] * planner.model.flops_per_row
    assert c["gate_flops"] == c["gate_model_rows"] * planner.model.flops_per_row > 0
    assert c["time"] >= c["plan_time"] > 0 and gp.replan_rate == pytest.approx(1 / 3)
    gp.reset_counters()
    assert gp.counters["steps"] == 0


# --------------------------------------------------------------- bad input
def test_mismatched_keys():
    gate = CB(1.0).set_keys(observation="obs")
    with pytest.raises(ValueError, match="key mismatch for 'observation'"):
        GatedPlanner(tiny_planner(), gate)
    gp = GatedPlanner(tiny_planner(), CB(1.0))
    with pytest.raises(KeyError, match="unknown key name"):
        gp.set_keys(plan="x")


@pytest.mark.parametrize("scale, key", [("model", K.PLAN_OBS_MODEL_SCALE), ("mixture", K.PLAN_OBS_SCALE)])
def test_planner_without_distributions(scale, key):
    planner = tiny_planner()
    planner.out_keys = [k for k in planner.out_keys if k != key]
    with pytest.raises(ValueError, match="does not write it"):
        GatedPlanner(planner, FUT(1.0, 2, scale=scale))
    with pytest.raises(TypeError, match="CEMPlanner-like"):
        GatedPlanner(object(), NSkip(1))
    with pytest.raises(TypeError, match="ReplanGate"):
        GatedPlanner(tiny_planner(), lambda td: td)


# ------------------------------------------------------------- calibration
def test_calibrate_nskip_to_a_rate():
    runs = []
    result = calibrate_threshold(ToyEnv(noise=(0.1, 0.1), lengths=(1000, 1000)), tiny_planner(horizon=8),
                                 lambda n: NSkip(int(n)), 0.25, initial=0, steps=24, iterations=6, tol=0.0,
                                 on_run=lambda t, r: runs.append((t, r)))
    assert result.threshold == 3 and result.rate == pytest.approx(0.25)
    assert result.history[0] == (0, 1.0)
    assert runs == result.history


def test_calibrate_cb_to_a_rate():
    torch.manual_seed(0)
    env = ToyEnv(noise=(0.05, 0.05), lengths=(1000, 1000))
    model = still_model()
    with torch.no_grad():
        model.max_logvar.fill_(2 * torch.log(torch.tensor(0.05)).item())
        model.min_logvar.fill_(-20.0)
        model.biases[-1][..., O:] = 10.0
    result = calibrate_threshold(env, tiny_planner(model, horizon=10), CB, 0.5, initial=1.0, steps=60,
                                 iterations=5, tol=0.1)
    assert abs(result.rate - 0.5) <= 0.1
    assert result.threshold == next(t for t, r in result.history if r == result.rate)


def test_calibrate_can_choose_by_a_monotone_fit_of_all_runs():
    planner = tiny_planner(horizon=10)

    def calibrate(pool):
        return calibrate_threshold(ToyEnv(noise=(0.05, 0.05), lengths=(1000, 1000)), planner, CB,
                                   0.3, initial=1.0, steps=30, iterations=4, tol=0.0, pool=pool)

    closest, pooled = calibrate(False), calibrate(True)
    assert pooled.history == closest.history  # the same runs; only the choice differs
    assert (pooled.threshold, pooled.rate) == pooled_threshold(closest.history, 0.3)
    nskip = calibrate_threshold(ToyEnv(noise=(0.1, 0.1), lengths=(1000, 1000)), tiny_planner(horizon=8),
                                lambda n: NSkip(int(n)), 0.25, initial=0, steps=24, iterations=6, tol=0.0, pool=True)
    assert nskip.threshold == 3 and isinstance(nskip.threshold, int)


def test_calibrate_reseeds_every_run():
    planner = tiny_planner(horizon=10)

    def calibrate(seed):
        return calibrate_threshold(ToyEnv(noise=(0.05, 0.05), lengths=(1000, 1000)), planner,
                                   CB, 0.5, initial=1.0, steps=30, iterations=3, tol=0.0, seed=seed).history

    first = calibrate(7)
    torch.rand(100)  # the global generator moves on; the seeded runs must not notice
    assert calibrate(7) == first
    assert calibrate(None) != calibrate(None)


def test_calibrate_bad_input():
    with pytest.raises(ValueError, match="target_rate"):
        calibrate_threshold(ToyEnv(), tiny_planner(), CB, 0.0, initial=1.0)
    with pytest.raises(TypeError, match="ReplanGate"):
        calibrate_threshold(ToyEnv(), tiny_planner(), lambda c: None, 0.5, initial=1.0)


# ------------------------------------------------------------------ refresh
def _with_refresh(kind="icem", gate=None, refresh_gate=None, population=4):
    from torchrl_aui.gated import Refresh

    planner = tiny_planner(kind=kind)
    cheap = PLANNERS[kind](planner.env, planning_horizon=H, population=population, elites=2, iterations=1)
    assert cheap.make_tensordict_primer().primers.shape == planner.make_tensordict_primer().primers.shape
    return GatedPlanner(planner, gate if gate is not None else NSkip(3),
                        Refresh(cheap, refresh_gate if refresh_gate is not None else NSkip(0)))


@both_planners
def test_refresh_renews_the_kept_rows_with_the_cheap_planner_and_counts_it_apart(kind):
    gp = _with_refresh(kind)
    env = gp.prepare_env(ToyEnv(noise=(0.1, 0.1), lengths=(1000, 1000)))
    td = env.rollout(9, gp)
    refreshed = td[K.GATE_REFRESH].squeeze(-1)
    first = torch.arange(9) == 0
    assert torch.equal(replans(td), first.expand(2, 9))  # N-Skip(3) never sees a plan older than one step
    assert torch.equal(refreshed, (~first).expand(2, 9))  # every kept row is refreshed (refresh gate N-Skip(0))
    assert not (refreshed & replans(td)).any()
    assert (td[K.PLAN_STEP] == 0).all()  # a refreshed row acts on its new plan's first step
    c = gp.counters
    assert (c["replans"], c["refreshes"], c["plan_calls"], c["refresh_calls"]) == (2, 16, 1, 8)
    per_refresh, per_plan = c["refresh_flops"] / c["refresh_calls"], c["plan_flops"] / c["plan_calls"]
    assert 0 < per_refresh < per_plan  # 4 candidates against 8
    assert c["refresh_time"] > 0 and GATE_REFRESH in gp.out_keys


def test_a_refresh_moves_the_kept_plan_and_leaves_the_other_rows_alone():
    gp = _with_refresh("icem", refresh_gate=NSkip(1))
    env = gp.prepare_env(ToyEnv(noise=(0.1, 0.1), lengths=(1000, 1000)))
    td = env.rollout(4, gp)
    refreshed = td[K.GATE_REFRESH].squeeze(-1)
    assert refreshed[:, 2].all() and not refreshed[:, 1].any()  # N-Skip(1): every other step
    kept, renewed = td[K.PLAN_ACTION][:, 1], td[K.PLAN_ACTION][:, 2]
    assert torch.equal(td[K.PLAN_ACTION][:, 0], kept)  # a kept plan is not touched
    assert not torch.equal(renewed[:, :-2], kept[:, 2:])  # the refresh re-optimised the shifted plan


def test_refresh_rows_decide_alone_in_a_batch():
    gp = _with_refresh("cem")
    env = gp.prepare_env(ToyEnv(noise=(0.1, 0.1), lengths=(3, 1000)))
    td = env.rollout(6, gp, break_when_any_done=False)
    replanned, refreshed = replans(td), td[K.GATE_REFRESH].squeeze(-1)
    assert replanned[0, 3] and not replanned[1, 3]  # row 0 was reset after 3 steps, row 1 was not
    assert refreshed[1, 3] and not refreshed[0, 3]
    assert torch.equal(replanned | refreshed, torch.ones_like(replanned).index_fill_(1, torch.tensor([0]), True))


def test_without_refresh_nothing_of_it_is_written_or_counted():
    gp = GatedPlanner(tiny_planner(), NSkip(1))
    td = gp.prepare_env(ToyEnv()).rollout(3, gp)
    assert K.GATE_REFRESH not in td.keys(True) and "refreshes" not in gp.counters
    assert K.GATE_REFRESH not in gp.out_keys


def test_refresh_refuses_a_planner_or_gate_that_cannot_refresh():
    from torchrl_aui.gated import Refresh
    from torchrl_aui.gates import Budget, Spread

    planner = tiny_planner(kind="cem")
    same = CEMPlanner(planner.env, planning_horizon=H, population=4, elites=2, iterations=1)
    with pytest.raises(TypeError, match="must be a CEMPlanner"):
        GatedPlanner(planner, NSkip(3), Refresh(ICEMPlanner(planner.env, planning_horizon=H, population=4,
                                                            elites=2, iterations=1), NSkip(0)))
    with pytest.raises(ValueError, match="horizon and key names"):
        GatedPlanner(planner, NSkip(3), Refresh(CEMPlanner(planner.env, planning_horizon=H - 1, population=4,
                                                           elites=2, iterations=1), NSkip(0)))
    other = tiny_planner(kind="cem")
    with pytest.raises(ValueError, match="the same object"):
        GatedPlanner(planner, NSkip(3), Refresh(other, NSkip(0)))
    with pytest.raises(ValueError, match="keeps per-row state or learns online"):
        GatedPlanner(planner, NSkip(3), Refresh(same, Budget(Spread(0.1), 0.2)))
    icem = tiny_planner(kind="icem")  # 2 elites, keep 0.3: 1 kept
    with pytest.raises(ValueError, match="as many kept elites"):
        GatedPlanner(icem, NSkip(3), Refresh(ICEMPlanner(icem.env, planning_horizon=H, population=8, elites=8,
                                                         iterations=1), NSkip(0)))
    with pytest.raises(TypeError, match="must be a Refresh"):
        GatedPlanner(planner, NSkip(3), (same, NSkip(0)))
