"""Plan against reality (issue #12 item 3): the figure from keys, the Experiment I re-run, the re-projections."""
from __future__ import annotations

import math

import pytest
import torch
from conftest import load_script
from tensordict import TensorDict

from torchrl_aui import keys as K
from torchrl_aui.experiments import plan_against_reality, run_episode
from torchrl_aui.experiments.replay import RngTape, episode_rollout, plan_figure_name, reproject
from torchrl_aui.gates import make_gate
from torchrl_aui.gates.projection import gaussian_kl
from torchrl_aui.viz.plans import (PROJECTION_KEYS, PROJECTION_OBS_LOC, PROJECTION_OBS_MODEL_SCALE,
                                     PROJECTION_OBS_SCALE, PROJECTION_REWARD_LOC, PROJECTION_REWARD_SCALE,
                                     PROJECTION_SCORE, PROJECTION_STEP, TASK_DIMS, default_dims, episode_plans,
                                     plot_plan_against_reality, plot_plan_overview)

T, H, O = 10, 4, 2
REPLANS = {0: "forced", 3: "gate", 7: "forced"}  # 7: the plan of step 3 is used up (H = 4)


def synthetic_rollout(projection: bool = False) -> TensorDict:
    """A rollout [T] with known plans: the plan made at t0 imagines state d = 100 t0 + 10 k + d after action k."""
    obs = torch.arange(T + 1, dtype=torch.float32).unsqueeze(-1).repeat(1, O) * 0.5
    obs[:, 1] += 3.0
    replan = torch.zeros(T, 1, dtype=torch.bool)
    score = torch.full((T, 1), 0.05)
    plan_loc, step = torch.zeros(T, H, O), torch.zeros(T, 1, dtype=torch.long)
    t0 = 0
    for t in range(T):
        if t in REPLANS:
            t0 = t
            replan[t] = True
            score[t] = float("nan") if REPLANS[t] == "forced" else 7.0
        step[t] = t - t0
        plan_loc[t] = 100.0 * t0 + 10.0 * torch.arange(H).unsqueeze(-1) + torch.arange(O)
    td = TensorDict({
        "observation": obs[:-1], ("next", "observation"): obs[1:], ("next", "reward"): -torch.arange(T * 1.0)[:, None],
        K.PLAN_OBS_LOC: plan_loc, K.PLAN_OBS_SCALE: torch.full((T, H, O), 0.1),
        K.PLAN_REWARD_LOC: plan_loc[..., :1] * 0.01, K.PLAN_REWARD_SCALE: torch.full((T, H, 1), 0.01),
        K.PLAN_STEP: step, K.GATE_REPLAN: replan, K.GATE_SCORE: score,
    }, [T])
    if projection:  # one judged step, t = 5, with a 2-step re-projection
        L = 3
        proj = {key: torch.full((T, L, 1 if "reward" in key else O), float("nan")) for key in PROJECTION_KEYS[1:-1]}
        proj[PROJECTION_OBS_LOC][5, :2] = torch.tensor([[50.0, 51.0], [60.0, 61.0]])
        for key in (PROJECTION_OBS_SCALE, PROJECTION_OBS_MODEL_SCALE, PROJECTION_REWARD_SCALE):
            proj[key][5, :2] = 0.2
        proj[PROJECTION_REWARD_LOC][5, :2, 0] = torch.tensor([-4.0, -5.0])
        td.update(proj)
        td.set(PROJECTION_STEP, torch.full((T, 1), -1).index_fill_(0, torch.tensor([5]), 2))
        td.set(PROJECTION_SCORE, torch.full((T, 1), float("nan")).index_fill_(0, torch.tensor([5]), 0.5))
    return td


def artists(ax, prefix):
    """``{gid: artist}`` of the lines of ``ax`` whose gid starts with ``prefix``."""
    return {line.get_gid(): line for line in ax.get_lines() if (line.get_gid() or "").startswith(prefix)}


def test_plan_segments_start_at_the_replanning_steps_and_markers_sit_there(tmp_path):
    td = synthetic_rollout()
    path = tmp_path / "sub" / "fig.png"
    fig = plot_plan_against_reality(td, dims=[1, 0], dim_names=["second", "first"], path=path, title="t",
                                    threshold=5.0)
    assert path.stat().st_size > 0
    state_axes, reward_ax, score_ax = fig.axes[:2], fig.axes[2], fig.axes[3]
    assert [ax.get_ylabel() for ax in fig.axes[:4]] == ["second", "first", "reward", "gate score"]
    real = td["observation"]
    for ax, d in zip(state_axes, (1, 0)):
        plans = artists(ax, "plan:")
        assert sorted(int(g.split(":")[1]) for g in plans) == sorted(REPLANS)
        for t0, until in ((0, 3), (3, 7), (7, T)):
            x, y = plans[f"plan:{t0}"].get_data()
            assert list(x) == list(range(t0, until + 1))  # from the replanning step to the next replan
            assert y[0] == real[t0, d]  # starts at the real state
            assert list(y[1:]) == [100.0 * t0 + 10.0 * k + d for k in range(until - t0)]
        tails = artists(ax, "plan-tail:")
        assert set(tails) == {"plan-tail:0", "plan-tail:7"}  # the plan of 3 was acted on over its whole horizon
        assert list(tails["plan-tail:0"].get_data()[0]) == [3, 4]  # faded beyond the next replan, to t0 + H
        assert tails["plan-tail:0"].get_alpha() < 1 and tails["plan-tail:0"].get_linewidth() < plans[
            "plan:0"].get_linewidth()
        x, y = artists(ax, "real")["real"].get_data()
        assert list(x) == list(range(T + 1)) and y[-1] == td["next", "observation"][-1, d]
    for ax in (*state_axes, reward_ax):
        markers = artists(ax, "replan:")
        assert list(markers["replan:gate"].get_data()[0]) == [t for t, why in REPLANS.items() if why == "gate"]
        assert list(markers["replan:forced"].get_data()[0]) == [t for t, why in REPLANS.items() if why == "forced"]
    rewards = artists(reward_ax, "plan:")
    x, y = rewards["plan:3"].get_data()
    assert list(x) == [3, 4, 5, 6, 7] and list(y[:4]) == pytest.approx([3.0, 3.1, 3.2, 3.3])
    assert rewards["plan:3"].get_drawstyle() == "steps-post"
    scores = artists(score_ax, "score:")
    assert list(scores["score:replan"].get_data()[0]) == [3]
    assert list(scores["score:kept"].get_data()[0]) == [t for t in range(T) if t not in REPLANS]
    assert score_ax.get_yscale() == "log" and artists(score_ax, "threshold")["threshold"].get_ydata()[0] == 5.0


def test_projections_are_drawn_from_the_real_state_at_the_judged_step():
    td = synthetic_rollout(projection=True)
    fig = plot_plan_against_reality(td, dims=[0])
    x, y = artists(fig.axes[0], "projection:")["projection:5"].get_data()
    assert list(x) == [5, 6, 7] and list(y) == [td["observation"][5, 0], 50.0, 60.0]
    x, y = artists(fig.axes[1], "projection:")["projection:5"].get_data()  # rewards of transitions 5 and 6
    assert list(x) == [5, 6, 7] and list(y) == [-4.0, -5.0, -5.0]
    assert not artists(plot_plan_against_reality(td, dims=[0], projections=False).axes[0], "projection")
    del td[PROJECTION_SCORE]
    with pytest.raises(KeyError, match="projection', 'score"):
        plot_plan_against_reality(td)


def test_default_dims_and_the_overview(tmp_path):
    assert [d for d, _ in TASK_DIMS["pets_cartpole"]] == [1, 0]  # [x, theta, x_dot, theta_dot]
    assert "pole angle" in TASK_DIMS["pets_cartpole"][0][1] and "cart position" in TASK_DIMS["pets_cartpole"][1][1]
    assert default_dims("unknown", 5) == ((0, "state dim 0"), (1, "state dim 1"))
    fig = plot_plan_against_reality(synthetic_rollout())
    assert [ax.get_ylabel() for ax in fig.axes[:2]] == ["state dim 0", "state dim 1"]
    plans = episode_plans(synthetic_rollout())
    assert [(p.start, p.until, p.forced) for p in plans] == [(0, 3, True), (3, 7, False), (7, 10, True)]
    fig = plot_plan_overview({"a": synthetic_rollout(), "b": synthetic_rollout(True)}, dim=1,
                             path=tmp_path / "o.png", thresholds={"a": 1.0})
    assert len(fig.axes) == 6 and (tmp_path / "o.png").stat().st_size > 0
    assert artists(fig.axes[1], "projection:") and not artists(fig.axes[0], "projection:")


def test_bad_input_names_the_key_or_the_dim():
    for key in (K.PLAN_OBS_SCALE, K.GATE_SCORE, ("next", "reward")):
        td = synthetic_rollout()
        del td[key]
        with pytest.raises(KeyError, match=repr(key).replace("(", r"\(").replace(")", r"\)")):
            plot_plan_against_reality(td)
    with pytest.raises(ValueError, match=r"state dim 2 is out of range.*has 2 dims"):
        plot_plan_against_reality(synthetic_rollout(), dims=[0, 2])
    with pytest.raises(ValueError, match="state dim -1"):
        plot_plan_against_reality(synthetic_rollout(), dims=[-1])
    with pytest.raises(ValueError, match="1 dim_names for 2 dims"):
        plot_plan_against_reality(synthetic_rollout(), dims=[0, 1], dim_names=["x"])
    with pytest.raises(ValueError, match=r"one episode.*batch \(2, 10\)"):
        plot_plan_against_reality(torch.stack([synthetic_rollout(), synthetic_rollout()]))


# ------------------------------------------------------------------ on the tiny task, with real gates
def test_experiment_one_rerun_earns_run_episodes_reward(checkpoint, tmp_path):
    for spec in ("nskip:n=2", "fut:beta=1,lookahead=2"):
        td, fig = plan_against_reality(checkpoint, spec, 1, planner={"plan_horizon": 6}, out=tmp_path)
        record = run_episode({"checkpoint": checkpoint, "spec": spec, "seed": 1, "planner": {"plan_horizon": 6}})
        assert float(td["next", "reward"].sum()) == record["reward"]
        assert "".join("1" if x else "0" for x in td[K.GATE_REPLAN].reshape(-1).tolist()) == record["replanned"]
        assert (tmp_path / plan_figure_name(spec, 1)).stat().st_size > 0
        assert f"seed 1: reward {record['reward']:.1f}" in fig._suptitle.get_text()
        assert (PROJECTION_STEP in td.keys(True)) == spec.startswith("fut")
    projections = artists(fig.axes[0], "projection:")
    judged = (~torch.isnan(td[K.GATE_SCORE].reshape(-1))).nonzero().squeeze(-1).tolist()
    assert sorted(int(g.split(":")[1]) for g in projections) == judged


def test_a_refreshed_episode_draws_each_refresh_as_a_new_plan_and_earns_run_episodes_reward(checkpoint, tmp_path):
    refresh = {"gate": "nskip:n=1", "population": 5, "iterations": 1}
    job = {"checkpoint": checkpoint, "spec": "nskip:n=5", "seed": 2, "planner": {"plan_horizon": 6}, "refresh": refresh}
    td, fig = plan_against_reality(checkpoint, "nskip:n=5", 2, planner={"plan_horizon": 6}, refresh=refresh,
                                   out=tmp_path / "refresh.png")
    record = run_episode(job)
    assert float(td["next", "reward"].sum()) == record["reward"]
    assert "".join("1" if x else "0" for x in td[K.GATE_REFRESH].reshape(-1).tolist()) == record["refreshed"]
    refreshed = td[K.GATE_REFRESH].reshape(-1).nonzero().squeeze(-1).tolist()
    assert refreshed and f"{len(refreshed)} refreshes (gate nskip:n=1; population 5, iterations 1)" in \
        fig._suptitle.get_text()
    plans = episode_plans(td)
    assert [p.start for p in plans if p.refreshed] == refreshed
    assert len(plans) == len(refreshed) + int(td[K.GATE_REPLAN].sum())
    marker = artists(fig.axes[0], "refresh")["refresh"]
    assert marker.get_xdata().tolist() == refreshed
    assert any("refresh" in t.get_text() for t in fig.axes[0].get_legend().get_texts())
    plain = plan_against_reality(checkpoint, "nskip:n=5", 2, planner={"plan_horizon": 6})[1]
    assert not artists(plain.axes[0], "refresh")


@pytest.mark.parametrize("spec", ["fut:beta=1,lookahead=1", "bicho:beta=2,lookahead=3",
                                  "bicho:beta=50,lookahead=4,align=plan_start,window=shrinking"])
def test_reprojection_replayed_is_what_the_gate_compared(checkpoint, spec):
    td, policy, tape = episode_rollout(checkpoint, spec, 0)
    gate = policy.gate
    counters = dict(gate.counters)
    before = torch.get_rng_state()
    reproject(td, gate, rng_states=tape.states)
    assert torch.equal(torch.get_rng_state(), before) and gate.counters == counters
    score, again = td[K.GATE_SCORE].reshape(-1), td[PROJECTION_SCORE].reshape(-1)
    judged = ~torch.isnan(score)
    assert judged.sum() >= 5 and torch.equal(torch.isnan(again), ~judged)
    assert torch.equal(again[judged], score[judged])  # the same particles as in the episode
    step = td[PROJECTION_STEP].reshape(-1)
    assert torch.equal(step[judged], td[K.GATE_STEPS].reshape(-1)[judged]) and (step[~judged] == -1).all()
    if spec.startswith("fut"):  # the KL of the recorded projection against the judged plan is the score
        for t in judged.nonzero().squeeze(-1).tolist():
            i = int(step[t])
            prev = td[t - 1]
            kl = gaussian_kl(td[PROJECTION_OBS_LOC][t, 0], td[PROJECTION_OBS_MODEL_SCALE][t, 0].square() + 1e-6,
                             prev[K.PLAN_OBS_LOC][i], prev[K.PLAN_OBS_MODEL_SCALE][i].square() + 1e-6).sum()
            assert float(kl) == pytest.approx(float(score[t]), rel=1e-4, abs=1e-6)
    else:  # BICHO compares rewards: the window is filled up to its length, NaN after
        length = gate.window_length(step[judged], td[K.PLAN_ACTION].shape[-2])
        filled = torch.isfinite(td[PROJECTION_REWARD_LOC][judged, :, 0]).sum(-1)
        assert torch.equal(filled, length)
        assert (td[PROJECTION_REWARD_SCALE][judged, 0] >= 0).all() and (td[PROJECTION_OBS_SCALE][judged, 0] >= 0).all()
    fresh = reproject(td.clone(), gate, seed=3)[PROJECTION_SCORE].reshape(-1)  # new particles: close, not equal
    assert torch.equal(torch.isnan(fresh), ~judged)


def test_reproject_refuses_a_gate_that_does_not_reproject(checkpoint):
    td, policy, tape = episode_rollout(checkpoint, "nskip:n=1", 0)
    with pytest.raises(TypeError, match="NSkip does not re-project"):
        reproject(td, policy.gate)
    fut = make_gate("fut:beta=1,lookahead=1")
    with pytest.raises(ValueError, match="rng_states has 2 entries for a rollout of 30 steps"):
        reproject(td, fut, rng_states=tape.states[:2])
    assert len(tape.states) == 30
    handles = len(policy._forward_pre_hooks)
    with RngTape(policy):
        assert len(policy._forward_pre_hooks) == handles + 1
    assert len(policy._forward_pre_hooks) == handles


def test_example_script(checkpoint, tmp_path, examples, capsys):
    script = load_script("examples", "plan_against_reality")
    with pytest.raises(SystemExit):
        script.main(["--help"])
    assert "python examples/plan_against_reality.py --checkpoint" in capsys.readouterr().out
    rollouts = script.main(["--checkpoint", checkpoint, "--gates", "baseline", "bicho:beta=1,lookahead=2",
                            "--seeds", "0", "--set", "plan_horizon=5", "--zoom", "0", "10", "--out", str(tmp_path)])
    specs = ("baseline", "bicho:beta=1,lookahead=2")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [plan_figure_name(s, 0, zoom) for s in specs for zoom in (None, (0, 10))] + ["overview_seed0.png"])
    assert plan_figure_name("baseline", 0, (0, 10)) == "baseline_seed0_steps0-10.png"
    assert rollouts["baseline", 0][K.PLAN_ACTION].shape[-2] == 5
    assert math.isfinite(float(rollouts["baseline", 0]["next", "reward"].sum()))
    with pytest.raises(ValueError, match="unknown field 'hidden'"):
        script.main(["--checkpoint", checkpoint, "--set", "hidden=3", "--out", str(tmp_path)])
    graded = script.main(["--checkpoint", checkpoint, "--gates", "nskip:n=4", "--seeds", "1", "--set", "plan_horizon=5",
                          "--refresh", "nskip:n=0", "population=5", "iterations=1", "--out", str(tmp_path / "g")])
    assert [p.name for p in (tmp_path / "g").iterdir()] == ["nskip_n4_refresh_nskip_n0_seed1.png"]
    assert int(graded["nskip:n=4", 1][K.GATE_REFRESH].sum()) > 0
