"""The task suite: env specs, reward equality, seeding, kinematics and task-specific physics."""
from __future__ import annotations

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_aui.tasks import Task, get_task, list_tasks, make_env
from torchrl_aui.tasks import task as task_module
from torchrl_aui.tasks.adapters import (
    dmc_cheetah_speed,
    inverted_pendulum_termination,
    tolerance,
)
from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.tasks.halfcheetah import PetsHalfCheetahEnv
from torchrl_aui.tasks.pusher import GOAL, PetsPusherEnv, pusher_cost
from torchrl_aui.tasks.reacher import PetsReacherEnv, reacher_fk

torch.set_num_threads(1)

TASKS = [t for t in list_tasks() if not t.startswith("test_")]  # the library's, not the tiny test task of conftest
PETS_PAPER = {
    "pets_cartpole": dict(population=400, elites=40, num_layers=3, hidden=500),
    "pets_reacher": dict(population=400, elites=40, num_layers=4, hidden=200,
                         weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)),
    "pets_pusher": dict(population=500, elites=50, num_layers=3, hidden=200,
                        weight_decays=(2.5e-4, 5e-4, 5e-4, 7.5e-4)),
    "pets_halfcheetah": dict(population=500, elites=50, num_layers=4, hidden=200,
                             weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)),
}


def test_all_tasks_registered():
    expected = {
        "pets_cartpole", "pets_reacher", "pets_pusher", "pets_halfcheetah", "gym_halfcheetah",
        "gym_pusher", "gym_invertedpendulum", "dmc_cartpole_swingup", "dmc_cheetah_run",
    }
    assert expected <= set(TASKS)


@pytest.mark.parametrize("name", TASKS)
def test_env_specs(name):
    task = get_task(name)
    env = make_env(task, seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].shape[-1] == task.obs_dim
    assert env.observation_spec["observation"].dtype == torch.float32
    assert env.action_spec.shape[-1] == task.action_dim
    low, high = task.action_bounds()
    assert torch.equal(low, env.action_spec.space.low.float())
    assert torch.equal(high, env.action_spec.space.high.float())


@pytest.mark.parametrize("name", TASKS)
def test_reward_fn_matches_env(name):
    task = get_task(name)
    env = make_env(task, seed=1)
    td = env.rollout(40, break_when_any_done=True)
    reward = task.reward_fn(td["observation"], td["action"], td["next", "observation"])
    assert reward.shape == td.shape
    torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", TASKS)
def test_seeded_reset(name):
    first = make_env(name, seed=3).reset()["observation"]
    again = make_env(name, seed=3).reset()["observation"]
    other = make_env(name, seed=4).reset()["observation"]
    assert torch.equal(first, again)
    assert not torch.equal(first, other)


@pytest.mark.parametrize("name", TASKS)
def test_processing_round_trip_and_mask_form(name):
    task = get_task(name)
    obs, nxt = torch.randn(2, 6, task.obs_dim).unbind(0)
    torch.testing.assert_close(task.obs_postproc(obs, task.targ_proc(obs, nxt)), nxt)
    mask = task.obs_postproc(torch.ones(task.obs_dim), torch.zeros(task.obs_dim))
    pred = torch.randn(6, task.obs_dim)
    torch.testing.assert_close(task.obs_postproc(obs, pred), obs * mask + pred)
    assert task.obs_preproc(obs).shape == (6, task.model_in_dim - task.action_dim)


@pytest.mark.parametrize("name", ["pets_cartpole", "pets_reacher"])
def test_large_preset_plans_more_with_the_cpu_net(name):
    """``large`` is the Experiment I planner (200 candidates, 5 iterations, 10 particles) over the cpu net."""
    task = get_task(name)
    cpu, large = task.preset("cpu"), task.preset("large")
    assert (large.population, large.elites, large.iterations, large.particles) == (200, 20, 5, 10)
    assert large.replace(population=100, elites=10, iterations=3, particles=5) == cpu


@pytest.mark.parametrize("name", TASKS)
def test_presets(name):
    task = get_task(name)
    assert {"cpu", "paper"} <= set(task.presets)
    cpu, paper = task.preset("cpu"), task.preset("paper")
    assert (cpu.population, cpu.elites, cpu.iterations, cpu.particles) == (100, 10, 3, 5)
    assert (paper.iterations, paper.alpha, paper.particles) == (5, 0.1, 20)
    assert (paper.ensemble_size, paper.lr) == (5, 1e-3)
    assert cpu.task_horizon == paper.task_horizon
    for field, value in PETS_PAPER.get(name, {}).items():
        assert getattr(paper, field) == value


@pytest.mark.parametrize("name", TASKS)
def test_cpu_preset_plans(name):
    task = get_task(name)
    model = make_model(task, "cpu")
    planner = make_planner(task, model, "cpu")
    td = planner(make_env(task, seed=0).reset())
    low, high = task.action_bounds()
    assert td["action"].shape == (task.action_dim,)
    assert bool(((td["action"] >= low) & (td["action"] <= high)).all())


def test_reacher_fk_matches_mujoco_site():
    env = PetsReacherEnv()
    model, data = env.model, env.data
    rng = np.random.default_rng(0)
    q = rng.uniform(model.jnt_range[:7, 0], model.jnt_range[:7, 1], size=(64, 7))
    sites = []
    for row in q:
        data.qpos[:7] = row
        mujoco.mj_kinematics(model, data)
        sites.append(data.site("ee").xpos.copy())
    fk = reacher_fk(torch.as_tensor(q))
    torch.testing.assert_close(fk, torch.as_tensor(np.stack(sites)), rtol=0, atol=1e-4)
    fk32 = reacher_fk(torch.as_tensor(q, dtype=torch.float32))
    torch.testing.assert_close(fk32.double(), torch.as_tensor(np.stack(sites)), rtol=0, atol=1e-4)


def test_reacher_goal_resampled_per_reset():
    env = make_env("pets_reacher", seed=0)
    goals = torch.stack([env.reset()["observation"][7:10] for _ in range(30)])
    assert goals.std(0).min() > 0.05 and goals.std(0).max() < 0.2
    arm = env.reset()["observation"]
    assert torch.equal(arm[:7], torch.zeros(7)) and torch.equal(arm[10:], torch.zeros(7))


def _gripper_on_table_beside_object(env: PetsPusherEnv):
    qpos = env.init_qpos.copy()
    qpos[[1, 3, 5]] = 0.469, -0.177, -0.297
    qvel = np.zeros(env.model.nv)
    env.set_state(qpos, qvel)
    wrist = env.data.body("tips_arm").xpos.copy()
    heading = env.data.body("r_wrist_roll_link").xmat.reshape(3, 3)[:, 0]
    spot = wrist + 0.08 * heading
    home = env.model.body("object").pos
    qpos[7], qpos[8] = spot[1] - home[1], spot[0] - home[0]
    env.set_state(qpos, qvel)


def test_pusher_object_moves_when_pushed():
    env = PetsPusherEnv()
    env.reset(seed=0)
    _gripper_on_table_beside_object(env)
    obj0 = env.data.body("object").xpos.copy()
    assert abs(obj0[2] + 0.275) < 1e-9
    action = np.zeros(7)
    action[0] = 2.0
    for _ in range(25):
        obs, *_ = env.step(action)
    moved = np.linalg.norm(obs[17:20] - obj0)
    assert moved > 0.2
    assert np.linalg.norm(obs[14:16] - obs[17:19]) < 0.2


def test_pusher_reset_and_cost():
    obs = make_env("pets_pusher", seed=0).reset()["observation"]
    assert torch.linalg.vector_norm(obs[17:19] - torch.tensor([0.60, -0.30])) < 0.1
    nxt = torch.zeros(20)
    nxt[14:17] = torch.tensor([0.1, 0.2, 0.3])
    nxt[17:20] = torch.tensor([0.5, -0.5, -0.3])
    action = torch.full((7,), 0.5)
    goal_l1 = sum(abs(g - o) for g, o in zip(GOAL, (0.5, -0.5, -0.3)))
    expected = 0.5 * (0.4 + 0.7 + 0.6) + 1.25 * goal_l1 + 0.1 * 7 * 0.25
    assert abs(float(pusher_cost(torch.zeros(20), action, nxt)) - expected) < 1e-6


def test_pusher_object_at_rest_without_contact():
    env = PetsPusherEnv()
    obs0, _ = env.reset(seed=0)
    assert env.model.body_mass[env.model.body("object").id] > 0.1
    for _ in range(10):
        obs, *_ = env.step(np.zeros(7))
    np.testing.assert_allclose(obs[17:20], obs0[17:20], atol=1e-12)


def test_halfcheetah_velocity_observation():
    env = PetsHalfCheetahEnv()
    obs, _ = env.reset(seed=0)
    assert obs[0] == 0.0
    x = env.data.qpos[0]
    obs, reward, *_ = env.step(np.full(6, 0.5))
    assert abs(obs[0] - (env.data.qpos[0] - x) / 0.05) < 1e-12
    assert abs(reward - (obs[0] - 0.1 * 6 * 0.25)) < 1e-12
    np.testing.assert_array_equal(obs[1:9], env.data.qpos[1:])


@pytest.mark.parametrize("name", ["icem_cpu", "icem_clamp", "icem_clamp_pitch"])
def test_halfcheetah_recipe_trains_with_its_collection_budget_and_resumes(tmp_path, name):
    """The CPU recipes of docs/results/halfcheetah.md (a 50 % Spread budget), at a tiny size."""
    from torchrl_aui.training import train

    preset = get_task("pets_halfcheetah").preset(name)
    assert (preset.planner, preset.task_horizon, preset.plan_horizon, preset.online_episodes) == ("icem", 1000, 30, 100)
    assert preset == get_task("pets_halfcheetah").preset("icem_cpu").replace(
        state_margin=None if name == "icem_cpu" else 0.0, unclamped_dims=(2,) if name == "icem_clamp_pitch" else ())
    tiny = dict(task_horizon=40, population=8, elites=2, iterations=1, particles=5, epochs=1, hidden=16)
    first = train("pets_halfcheetah", name, episodes=1, seed=0, out_dir=tmp_path, gate="spread:budget=0.5",
                  progress=False, logger=None, **tiny)
    resumed = train("pets_halfcheetah", name, episodes=2, seed=0, out_dir=tmp_path, gate="spread:budget=0.5",
                    resume=True, progress=False, logger=None, **tiny)
    assert [r["iteration"] for r in resumed.rows] == [0, 1, 2]
    assert resumed.rows[1]["episode_reward"] == first.rows[1]["episode_reward"]
    assert 0 < resumed.rows[2]["replans"] < 40
    if name != "icem_cpu":  # the bounds are fitted on the buffer and saved with the model, the pitch's left free
        bounded = [d for d in range(18) if d not in preset.unclamped_dims]
        assert bool(torch.isfinite(resumed.model.state_low[bounded]).all())
        assert bool((resumed.model.state_low < 0).any())
        assert resumed.model.state_low[list(preset.unclamped_dims)].tolist() == [-math.inf] * len(preset.unclamped_dims)
        assert "state_high" in torch.load(tmp_path / "checkpoint.pt", weights_only=False)["model"]


def test_inverted_pendulum_termination_matches_env():
    task = get_task("gym_invertedpendulum")
    assert task.termination_fn is inverted_pendulum_termination
    env = make_env(task, seed=0)
    terminations = 0
    for _ in range(5):
        td = env.rollout(200, break_when_any_done=True)
        done = task.termination_fn(td["observation"], td["action"], td["next", "observation"])
        assert torch.equal(done, td["next", "terminated"].squeeze(-1))
        terminations += int(done.sum())
    assert terminations == 5
    o = torch.zeros(3, 4)
    nxt = torch.tensor([[0.0, 0.19, 0, 0], [0.0, -0.21, 0, 0], [float("nan"), 0, 0, 0]])
    assert task.termination_fn(o, o[:, :1], nxt).tolist() == [False, True, True]
    assert task.reward_fn(o, o[:, :1], nxt).tolist() == [1.0, 0.0, 0.0]


def test_dmc_cheetah_speed_matches_sensor():
    env = make_env("dmc_cheetah_run", seed=0)
    physics = env.base_env._env.physics
    td = env.reset()
    speeds, sensor = [], []
    for _ in range(30):
        td = env.rand_step(td)
        nxt = td["next", "observation"]
        qpos, qvel = torch.as_tensor(physics.data.qpos[1:]), torch.as_tensor(physics.data.qvel)
        speeds.append(dmc_cheetah_speed(torch.cat([qpos, qvel])))
        sensor.append(physics.speed())
        torch.testing.assert_close(dmc_cheetah_speed(nxt).double(), speeds[-1], rtol=0, atol=1e-5)
        td = step_mdp(td)
    sensor = torch.tensor(sensor, dtype=torch.float64)
    torch.testing.assert_close(torch.stack(speeds), sensor, rtol=0, atol=1e-10)


def test_dmc_sub_steps_keep_reward_exact():
    task = get_task("dmc_cartpole_swingup")
    env = make_env(task, seed=0, n_sub_steps=4)
    td = env.rollout(300, break_when_any_done=True)
    assert td.shape == (250,)
    reward = task.reward_fn(td["observation"], td["action"], td["next", "observation"])
    torch.testing.assert_close(reward, td["next", "reward"].squeeze(-1), rtol=0, atol=1e-5)


def test_tolerance_matches_dm_control():
    from dm_control.utils import rewards

    x = np.linspace(-12, 25, 371)
    cases = [
        dict(margin=2),
        dict(margin=1, value_at_margin=0, sigmoid="quadratic"),
        dict(bounds=(10, float("inf")), margin=10, value_at_margin=0, sigmoid="linear"),
        dict(bounds=(-1, 1), margin=0),
    ]
    for kw in cases:
        ours = tolerance(torch.as_tensor(x), **kw)
        torch.testing.assert_close(ours, torch.as_tensor(rewards.tolerance(x, **kw)), rtol=0, atol=1e-12)


def test_obs_size_mismatch_fails_at_construction():
    base = get_task("pets_reacher")
    wrong = Task(name="reacher_wrong_obs", make_base_env=base.make_base_env, obs_dim=16,
                 action_dim=7, reward_fn=base.reward_fn, presets=base.presets)
    with pytest.raises(ValueError, match=r"\(17,\).*\(16,\)"):
        make_env(wrong)


def test_unknown_names_list_known_ones():
    with pytest.raises(KeyError, match="pets_reacher"):
        get_task("pets_reacherr")
    with pytest.raises(KeyError, match="paper"):
        get_task("pets_pusher").preset("fast")


def test_docs_registration_snippet_runs(monkeypatch):
    text = (Path(__file__).resolve().parents[1] / "docs" / "tasks.md").read_text()
    section = text.split("## Registering your own task", 1)[1]
    snippet = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.setattr(task_module, "_REGISTRY", dict(task_module._REGISTRY))
    exec(compile(snippet, "docs/tasks.md", "exec"), {})
    assert "my_pendulum" in list_tasks()
