"""Gate combinators: MaxAge, Warmup, Probe and Budget, alone, composed and in the gated loop."""
from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_aui import keys as K
from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import (FSA, Budget, GateWrapper, MaxAge, NSkip, Probe, ReplanGate, Spread, Warmup,
                               gate_label, make_gate)
from torchrl_aui.gates.registry import describe_gate
from torchrl_aui.tasks import get_task, make_env
from torchrl_aui.training import train

H = 12


class Phased(ReplanGate):
    """A test double of a learning model's gate: score = scale * age * (4 in the first ``early`` steps, else 1) * noise.

    The phase ``t`` is the observation; ``scale`` is set by the test (a model whose spread shrinks).
    """

    required = ("observation",)
    threshold_name = "tau"

    def __init__(self, tau: float = 1.0, early: int = 10, seed: int = 0):
        super().__init__()
        self.tau, self.early, self.scale = tau, early, 1.0
        self.noise = torch.Generator().manual_seed(seed)

    def trust(self, td, step):
        t = td.get("observation")[:, 0]
        phase = torch.where(t < self.early, 4.0, 1.0)
        noise = torch.exp(0.3 * torch.randn(step.shape, generator=self.noise))
        score = self.scale * step * phase * noise
        return score <= self.tau, score


def run_episode(gate: ReplanGate, steps: int, td: TensorDict | None = None) -> tuple[str, TensorDict]:
    """One episode of the gated loop without a planner: a replan restarts the plan; ``"0"``/``"1"`` per step."""
    td = td if td is not None else TensorDict({}, [1])
    stored = torch.tensor([[H - 1]])
    out = []
    for t in range(steps):
        td["is_init"] = torch.tensor([[t == 0]])
        td["observation"] = torch.tensor([[float(t)]])
        td["plan", "action"] = torch.zeros(1, H, 1)
        td["plan", "step"] = stored
        td = gate(td)
        replan = bool(td[K.GATE_REPLAN])
        candidate = 0 if t == 0 else int(stored) + 1
        stored = torch.tensor([[0 if replan else candidate]])
        out.append("1" if replan else "0")
    return "".join(out), td


def rate(marks: str, start: int = 0, stop: int | None = None) -> float:
    part = marks[start:stop]
    return part.count("1") / len(part)


# ----------------------------------------------------------------- MaxAge
def test_max_age_caps_any_gate_and_composes():
    gate = make_gate("spread:tau=100,max_age=4")
    assert isinstance(gate, MaxAge) and gate.max_age == 4 and isinstance(gate.innermost, Spread)
    assert gate.with_max_age(None) is gate.gate and gate.with_max_age(2).max_age == 2
    assert MaxAge(MaxAge(NSkip(9), 5), 3).max_age == 3
    with pytest.raises(ValueError, match="max_age must be"):
        MaxAge(NSkip(3), 0)


# ----------------------------------------------------------------- Warmup
def test_warmup_forces_replans_until_a_fit_has_seen_enough_and_remembers_it():
    gate = make_gate("nskip:n=3,warmup=50")
    assert isinstance(gate, Warmup) and gate.refits_on_model_update
    assert run_episode(gate, 8)[0] == "11111111"
    gate.on_model_update(None, TensorDict({}, [49]))
    assert not gate.warm
    gate.on_model_update(None, TensorDict({}, [50]))
    assert run_episode(gate, 8)[0] == "10001000"
    again = make_gate("nskip:n=3,warmup=50")
    again.load_state_dict(gate.state_dict())
    assert again.warm and gate_label("nskip:n=24,warmup=1350") == "WARMUP1350-NSKIP24"


# ------------------------------------------------------------------ Probe
def test_probe_records_every_probe_on_the_rows_the_gate_judged():
    gate = Probe(NSkip(2), {"phased": Phased(tau=1e9)})
    marks, _ = run_episode(gate, 7)
    assert marks == "1001001"
    assert [age for age, _ in gate.log] == [1, 2, 3, 1, 2, 3]
    assert all(set(scores) == {"phased"} and scores["phased"] > 0 for _, scores in gate.log)


# -------------------------------------------------------------- wrappers
def test_a_wrapper_shares_keys_and_counters_with_its_gate():
    inner = FSA(0.5).calibrate(torch.ones(4))
    gate = Budget(MaxAge(inner, 5), 0.2)
    gate.set_keys(observation="obs")
    assert inner.keys["observation"] == "obs" and gate.required == inner.required
    assert gate.counters is inner.counters
    gate.reset_counters()
    assert gate.counters is inner.counters and gate.counters["rows"] == 0
    assert gate.refits_on_model_update and gate.learns_online and not inner.learns_online
    assert describe_gate(gate).startswith("Budget(MaxAge(FSA(c=0.5")
    with pytest.raises(TypeError, match="wraps a ReplanGate"):
        GateWrapper(object())


# ----------------------------------------------------------------- Budget
@pytest.mark.parametrize("target", [0.1, 0.2])
def test_budget_holds_the_rate_while_the_scores_shrink_and_keeps_the_early_share(target):
    """The scores shrink 1.5x per episode (a learning model); a fixed threshold would drift from 100 % to ~0 %."""
    inner = Phased(tau=1.0)
    gate = Budget(inner, target)
    rates, early, late = [], [], []
    for episode in range(12):
        inner.scale = 1.5 ** -episode
        marks, _ = run_episode(gate, 100)
        rates.append(rate(marks))
        early.append(rate(marks, 0, 10))
        late.append(rate(marks, 10))
    assert max(abs(r - target) for r in rates[3:]) <= 0.03, rates
    assert [h["rate"] for h in gate.history] == rates[:-1]
    assert sum(early[3:]) / 9 > 2 * sum(late[3:]) / 9  # the expensive phase keeps more than its share


def test_a_budget_without_the_within_episode_correction_lags_a_learning_model():
    """gain=0 keeps each episode's threshold fixed: with shrinking scores it under-spends every episode."""
    inner = Phased(tau=1.0)
    gate = Budget(inner, 0.2, gain=0.0, trend=0.0)
    rates = []
    for episode in range(8):
        inner.scale = 1.5 ** -episode
        rates.append(rate(run_episode(gate, 100)[0]))
    assert all(r < 0.2 for r in rates[2:]), rates


@pytest.mark.parametrize("target", [0.1, 0.2])
def test_budget_slack_holds_each_episode_within_the_slack_when_the_scores_jump(target):
    """Scores 10x smaller, then 10x larger, every other episode: the controller alone misses; the slack does not."""
    rates = {}
    for slack in (None, 0.02):
        inner = Phased(tau=1.0)
        gate = Budget(inner, target, slack=slack)
        rates[slack] = []
        for episode in range(10):
            inner.scale = 10.0 ** -(episode % 2)
            rates[slack].append(rate(run_episode(gate, 100)[0]))
    assert max(abs(r - target) for r in rates[None][1:]) > 0.05, rates[None]
    assert max(abs(r - target) for r in rates[0.02][1:]) <= 0.02 + 1e-9, rates[0.02]


def test_budget_slack_keeps_the_early_share_when_the_scores_are_steady():
    inner = Phased(tau=1.0)
    gate = Budget(inner, 0.2, slack=0.02)
    early, late = [], []
    for episode in range(6):
        marks, _ = run_episode(gate, 100)
        early.append(rate(marks, 0, 10))
        late.append(rate(marks, 10))
    assert sum(early[1:]) > 2 * sum(late[1:])
    assert make_gate("spread:budget=0.2,budget_slack=0.02").slack == 0.02
    assert gate_label("spread:budget=0.2,budget_slack=0.02") == "SPREAD@0.2,slack=0.02"
    with pytest.raises(ValueError, match="slack must be in"):
        Budget(Spread(tau=1.0), 0.1, slack=0.2)


def test_budget_state_round_trips_through_state_dict():
    inner = Phased(tau=1.0, seed=3)
    gate = Budget(inner, 0.2)
    for episode in range(3):
        inner.scale = 0.5 ** episode
        run_episode(gate, 60)
    copy_ = copy.deepcopy(gate)
    fresh = Budget(Phased(tau=1.0, seed=3), 0.2)
    fresh.load_state_dict(gate.state_dict())
    fresh.gate.noise.set_state(gate.gate.noise.get_state())
    fresh.gate.scale = copy_.gate.scale = inner.scale = 0.25
    assert run_episode(fresh, 60)[0] == run_episode(gate, 60)[0] == run_episode(copy_, 60)[0]
    assert fresh.history == gate.history


def test_budget_ignores_a_one_call_episode_and_needs_is_init():
    gate = Budget(Phased(), 0.2)
    td = TensorDict({"is_init": torch.tensor([[True]]), "observation": torch.zeros(1, 1),
                     ("plan", "action"): torch.zeros(1, H, 1), ("plan", "step"): torch.tensor([[0]])}, [1])
    gate(td)  # a collector's probe call
    run_episode(gate, 30)
    run_episode(gate, 30)
    assert [h["steps"] for h in gate.history] == [30]
    with pytest.raises(KeyError, match="InitTracker"):
        Budget(Phased(), 0.2)(td.exclude("is_init"))


def test_budget_batch_rows_share_the_controller_and_keep_their_own_counts():
    inner = Phased(tau=1.0)
    gate = Budget(inner, 0.25)
    B = 3
    for episode in range(6):
        stored = torch.full((B, 1), H - 1)
        td, spent = TensorDict({}, [B]), torch.zeros(B, 1, dtype=torch.long)
        for t in range(40):
            td["is_init"] = torch.full((B, 1), t == 0)
            td["observation"] = torch.full((B, 1), float(t))
            td["plan", "action"] = torch.zeros(B, H, 1)
            td["plan", "step"] = stored
            td = gate(td)
            replan = td[K.GATE_REPLAN]
            spent += replan
            stored = torch.where(replan, 0, stored + 1)
        assert td[K.GATE_EPISODE_STEPS].squeeze(-1).tolist() == [40] * B
        assert torch.equal(td[K.GATE_EPISODE_REPLANS], spent)
    assert abs(gate.history[-1]["rate"] - 0.25) <= 0.03 and gate.history[-1]["steps"] == 40 * B


@pytest.mark.parametrize("spec, label", [("spread:budget=0.15", "SPREAD@0.15"),
                                         ("fut:lookahead=1,budget=0.2", "FUT01@0.2"),
                                         ("fsa:c=0.9,budget=0.1,budget_gain=5", "FSA@0.1,gain=5")])
def test_budget_specs(spec, label):
    gate = make_gate(spec)
    assert isinstance(gate, Budget) and gate_label(spec) == label
    assert gate.threshold_name == "" and gate.theta is None
    assert not isinstance(make_gate("spread:tau=0.1"), GateWrapper)


@pytest.mark.parametrize("bad, match", [("spread:budget=0", "rate is a fraction"),
                                        ("spread:budget=1.5", "rate is a fraction"),
                                        ("spread:tau=1,budget_gain=3", "need budget"),
                                        ("spread:budget=0.2,budget_gain=-1", "gain must be >= 0"),
                                        ("spread:budget=0.2,budget_memory=0", "memory must be")])
def test_bad_budget_specs(bad, match):
    with pytest.raises((TypeError, ValueError), match=match):
        make_gate(bad)


def test_budget_thresholds_are_scores_at_the_reference_quantile():
    gate = Budget(Spread(tau=math.inf), 0.5, min_scores=5, gain=0.0)
    scale = torch.arange(1.0, 11.0).view(1, 10, 1)
    td = TensorDict({("plan", "action"): torch.zeros(1, 10, 1), ("plan", "obs", "scale"): scale}, [1])
    for t in range(6):
        td["is_init"], td["plan", "step"] = torch.tensor([[t == 0]]), torch.tensor([[t]])
        td = gate(td)
    td["is_init"], td["plan", "step"] = torch.tensor([[True]]), torch.tensor([[0]])
    gate(td)
    # the first episode: one forced replan, then the scores of candidate steps 2..6 (3..7), trusted by
    # tau = inf; half of 6 steps is 3 replans, two more than the forced one: the third-largest score
    assert gate.history[0]["rate"] == pytest.approx(1 / 6) and gate.theta == 5.0


# --------------------------------------------------- training and collectors
@pytest.mark.parametrize("spec", ["spread:budget=0.3", "spread:budget=0.3,budget_slack=0.05"])
def test_a_budgeted_run_resumes_exactly(tmp_path, spec):
    def run(name, episodes, resume=False):
        return train("test_point1d", "cpu", out_dir=tmp_path / name, progress=False, logger=None, seed=5,
                     episodes=episodes, gate=spec, resume=resume)

    full = run("full", 4)
    run("part", 2)
    resumed = run("part", 4, resume=True)
    assert [r["replans"] for r in resumed.rows] == [r["replans"] for r in full.rows]
    assert resumed.rewards == full.rewards
    assert resumed.policy.gate.history == full.policy.gate.history
    assert len(full.policy.gate.history) == 3  # planner episodes 1-3 closed; the collector's probe call dropped


@pytest.mark.filterwarnings("ignore:SharedMemWeightSyncScheme was created without:FutureWarning")
def test_each_worker_of_a_multiprocess_collector_holds_the_rate():
    from torchrl.collectors import MultiSyncCollector

    task = get_task("pets_cartpole")
    preset = task.preset("cpu").replace(population=20, elites=4, iterations=1, particles=5, task_horizon=40)
    planner = make_planner(task, make_model(task, preset), preset)
    policy = GatedPlanner(planner, make_gate("spread:budget=0.25"))
    envs = [lambda: policy.prepare_env(make_env(task)) for _ in range(2)]
    collector = MultiSyncCollector(envs, policy, frames_per_batch=2 * 40, total_frames=2 * 40 * 6,
                                   reset_at_each_iter=True)
    rates = []
    try:
        for batch in collector:
            rates.append(batch[K.GATE_REPLAN].reshape(2, -1).float().mean(-1))
            collector.update_policy_weights_()  # a trainer's weight sync leaves the controllers alone
    finally:
        collector.shutdown()
    late = torch.stack(rates[3:])
    assert (late - 0.25).abs().max() <= 2 / 40, rates  # within two replans of 10 per 40-step episode
    assert policy.gate.history == []  # each worker process learns in its own copy
