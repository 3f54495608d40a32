"""The trainer hooks of ``torchrl_aui.training.hooks``, each on its own, and a user hook through ``train``."""
import csv
import json
import math
import shutil

import pytest
import torch
from conftest import TINY
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.trainers import TrainerHookBase

from torchrl_aui.factory import make_model
from torchrl_aui.gates import FSA, ReplanGate
from torchrl_aui.models.train import EnsembleNLLLoss
from torchrl_aui.tasks import make_env
from torchrl_aui.training import (
    METRICS, Checkpointing, EpisodeMetrics, EpisodeSeeding, GateRefresh, ModelFit, RunContext, StoreTransitions,
    load_checkpoint, save_checkpoint, train,
)

PRESET = TINY.preset("cpu")


def transitions(n: int, start: float = 0.0) -> TensorDict:
    """``n`` transitions of the tiny task's dynamics, ``x' = x + 0.2 a``; observation ``i`` is ``start + i / n``."""
    obs = (start + torch.arange(n, dtype=torch.float32) / n).unsqueeze(-1)
    action = torch.rand(n, 1) * 2 - 1
    nxt = obs + 0.2 * action
    return TensorDict({"observation": obs, "action": action,
                       ("next", "observation"): nxt, ("next", "reward"): -(nxt - 1).square()}, [n])


def filled_buffer(data: TensorDict) -> ReplayBuffer:
    buffer = ReplayBuffer(storage=LazyTensorStorage(1000))
    buffer.extend(data)
    return buffer


def test_store_transitions_adds_the_flattened_transitions_only():
    buffer = ReplayBuffer(storage=LazyTensorStorage(100))
    hook = StoreTransitions(buffer)
    batch = transitions(12).reshape(3, 4)
    batch["plan", "action"] = torch.zeros(3, 4, 8, 1)
    assert hook.extend(batch) is batch
    stored = buffer[: len(buffer)]
    assert stored.batch_size == torch.Size([12])
    assert torch.equal(stored["observation"], batch["observation"].reshape(12, 1))
    assert "plan" not in stored.keys()


def test_model_fit_reduces_the_training_nll_on_a_small_buffer():
    torch.manual_seed(0)
    model = make_model(TINY, PRESET)
    ctx = RunContext(seed=3, iteration=1)
    buffer = filled_buffer(transitions(200))
    fit = ModelFit(ctx, model, buffer, PRESET)
    loss_fn, optimizer = EnsembleNLLLoss(model), torch.optim.Adam(model.parameters(), lr=1e-2)

    fit.pre_optim_steps()
    n_train = fit.train_data.shape[0]
    assert n_train == 180 and fit.holdout.shape[0] == 20
    same_iteration = ModelFit(ctx, make_model(TINY, PRESET), buffer, PRESET)
    same_iteration.pre_optim_steps()
    assert torch.equal(same_iteration.holdout["observation"], fit.holdout["observation"])
    assert torch.equal(same_iteration.batches.indices, fit.batches.indices)
    features = model.features(fit.train_data["observation"], fit.train_data["action"])
    assert torch.allclose(model.input_loc, features.mean(0))
    fit.evaluate()
    before = ctx.fit_metrics["train_nll"]
    for _ in range(10):
        fit.pre_epoch(None)
        steps = 0
        while True:
            try:
                sub = fit.process_optim_batch(None)
            except StopIteration:
                break
            assert sub.batch_size[0] == model.ensemble_size and sub.batch_size[1] <= PRESET.batch_size
            losses = loss_fn(sub)
            optimizer.zero_grad()
            (losses["loss_nll"] + losses["loss_reg"]).backward()
            optimizer.step()
            steps += 1
        assert steps == math.ceil(n_train / PRESET.batch_size)
    fit.evaluate()
    assert set(ctx.fit_metrics) == {"train_nll", "train_mse", "holdout_nll", "holdout_mse"}
    assert ctx.fit_metrics["train_nll"] < before - 1.0


def test_episode_seeding_sets_the_same_seeds_for_the_same_iteration():
    env = make_env(TINY)
    ctx = RunContext(seed=7, iteration=2)
    hook = EpisodeSeeding(ctx, env)

    def draw():
        return env.reset()["observation"].clone(), torch.rand(3)

    hook.seed_episode()
    obs, noise = draw()
    torch.manual_seed(123)
    env.set_seed(123)
    hook.seed_episode()
    again = draw()
    assert torch.equal(obs, again[0]) and torch.equal(noise, again[1])

    hook.next_episode()
    assert ctx.iteration == 3
    third = draw()
    assert not torch.equal(obs, third[0]) and not torch.equal(noise, third[1])
    ctx.seed = 8
    ctx.iteration = 2
    hook.seed_episode()
    other_run = draw()
    assert not torch.equal(obs, other_run[0]) and not torch.equal(noise, other_run[1])


class RecordingLogger:
    def __init__(self):
        self.scalars = []

    def log_scalar(self, name, value, step):
        self.scalars.append((name, value, step))


def test_metrics_hook_writes_rows_csv_and_logger(tmp_path):
    totals = dict.fromkeys(["plan_time", "gate_time", "env_time", "plan_calls", "plan_model_rows",
                            "gate_model_rows", "replans", "nonfinite", "nonfinite_particles", "plan_flops",
                            "gate_flops"], 0.0)
    ctx = RunContext(seed=0)
    logger = RecordingLogger()
    hook = EpisodeMetrics(ctx, lambda: totals, tmp_path, logger=logger)
    hook.start()
    for iteration, replans in [(0, 0), (1, 12)]:
        ctx.iteration = iteration
        totals.update(replans=totals["replans"] + replans, plan_calls=totals["plan_calls"] + replans,
                      plan_time=totals["plan_time"] + 0.5 * iteration)
        batch = transitions(30)
        if iteration:
            batch["gate", "replan"] = (torch.arange(30) % 3 == 0).unsqueeze(-1)
        hook.end_episode(batch)
        ctx.fit_metrics = {"train_nll": -1.0 - iteration, "train_mse": 0.1, "holdout_nll": -0.5, "holdout_mse": 0.2}
        hook.record()
        hook.write()

    random, planned = ctx.rows
    assert set(random) == set(planned) == {*METRICS, "replanned"}
    assert planned["replanned"] == "100" * 10 and random["replanned"] == ""
    assert random["replans"] == 0 and planned["replans"] == 12 and planned["plan_calls"] == 12
    assert planned["replan_rate"] == pytest.approx(12 / 30) and planned["steps"] == 30
    assert planned["plan_time"] == 0.5 and random["plan_time"] == 0.0
    assert planned["episode_reward"] == pytest.approx(float(batch["next", "reward"].sum()))
    assert planned["train_nll"] == -2.0 and math.isnan(random["pred_error"])
    assert planned["wall_time"] > random["wall_time"] > 0
    assert planned["iteration_time"] == pytest.approx(
        planned["episode_time"] + planned["train_time"] + planned["log_time"])
    written = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    assert list(written[0]) == list(METRICS) and len(written) == 2
    decisions = [json.loads(line) for line in (tmp_path / "decisions.jsonl").read_text().splitlines()]
    assert decisions == [{"iteration": 0, "replanned": ""}, {"iteration": 1, "replanned": "100" * 10}]
    assert float(written[1]["replans"]) == 12 and float(written[1]["train_nll"]) == -2.0
    logged = {(name, step): value for name, value, step in logger.scalars}
    assert logged[("replans", 1)] == 12 and logged[("episode_reward", 0)] == random["episode_reward"]
    assert ("pred_error", 0) not in logged  # NaN is not logged


class Recorder(ReplanGate):
    """Trusts every plan; records what each ``on_model_update`` got."""

    def __init__(self):
        super().__init__()
        self.updates = []

    def trust(self, td, step):
        return torch.ones_like(step, dtype=torch.bool), step.float()

    def on_model_update(self, model, data):
        self.updates.append((model, data))


def test_gate_refresh_passes_the_model_and_the_last_refit_window_transitions():
    gate, model = Recorder(), make_model(TINY, PRESET)
    data = transitions(50)
    buffer = filled_buffer(data[:10])
    hook = GateRefresh(gate, model, buffer, refit_window=20)
    hook.refresh()
    buffer.extend(data[10:])
    hook.refresh()
    (m1, first), (m2, second) = gate.updates
    assert m1 is model and m2 is model
    assert torch.equal(first["observation"], data["observation"][:10])  # fewer than the window: all
    assert torch.equal(second["observation"], data["observation"][30:])
    assert torch.equal(second["next", "observation"], data["next", "observation"][30:])


class Counter(TrainerHookBase):
    """A user hook: counts calls and records each episode's reward; its state is both."""

    def __init__(self):
        self.calls, self.rewards = 0, []

    def register(self, trainer, name):
        trainer.register_module(name, self)
        trainer.register_op("batch_process", self.on_episode)

    def on_episode(self, batch):
        self.calls += 1
        self.rewards.append(float(batch["next", "reward"].sum()))

    def state_dict(self):
        return {"calls": self.calls, "rewards": list(self.rewards)}

    def load_state_dict(self, state_dict):
        self.calls, self.rewards = state_dict["calls"], list(state_dict["rewards"])


def checkpointing_of(path, ctx, seed, hooks):
    torch.manual_seed(seed)
    model = make_model(TINY, PRESET)
    return Checkpointing(path, ctx, model=model, optimizer=torch.optim.Adam(model.parameters()),
                         buffer=ReplayBuffer(storage=LazyTensorStorage(100)), gate=FSA(0.9),
                         record={"task": TINY.name, "seed": seed}, hooks=hooks)


def test_checkpointing_round_trips_through_state_dict(tmp_path):
    path = tmp_path / "checkpoint.pt"
    counter = Counter()
    counter.calls, counter.rewards = 4, [-3.0, -1.5]
    saved = checkpointing_of(path, RunContext(seed=1, iteration=3, rows=[{"iteration": 3}]), 1, {"counter": counter})
    saved.buffer.extend(transitions(40))
    loss = EnsembleNLLLoss(saved.model)(transitions(32).expand(PRESET.ensemble_size, 32))
    (loss["loss_nll"]).backward()
    saved.optimizer.step()
    saved.gate.on_model_update(saved.model, transitions(40))
    saved.save()

    payload = load_checkpoint(path, task=TINY.name)
    assert set(payload) == {"format", "version", "task", "seed", "iteration", "model", "optimizer", "buffer",
                            "rows", "gate", "hooks"}
    ctx = RunContext(seed=1)
    fresh = checkpointing_of(path, ctx, 2, {"counter": Counter()})
    fresh.buffer.extend(transitions(5))
    fresh.load_state_dict(payload)
    assert ctx.iteration == 4 and ctx.rows == [{"iteration": 3}]
    assert all(torch.equal(v, fresh.model.state_dict()[k]) for k, v in saved.model.state_dict().items())
    assert torch.equal(fresh.optimizer.state_dict()["state"][0]["exp_avg"],
                       saved.optimizer.state_dict()["state"][0]["exp_avg"])
    assert torch.equal(fresh.buffer[:]["observation"], saved.buffer[:]["observation"])
    assert torch.equal(fresh.gate.errors, saved.gate.errors) and fresh.gate.errors.numel() == 40
    assert fresh.hooks["counter"].state_dict() == {"calls": 4, "rewards": [-3.0, -1.5]}

    old = {k: v for k, v in payload.items() if k not in ("hooks", "format", "version")}
    save_checkpoint(path, old)
    before_hooks = checkpointing_of(path, RunContext(seed=1), 3, {"counter": Counter()})
    before_hooks.load_state_dict(load_checkpoint(path))
    assert before_hooks.hooks["counter"].calls == 0 and before_hooks.ctx.iteration == 4


def run(tmp_path, name, **kw):
    return train("test_point1d", "cpu", out_dir=tmp_path / name, progress=False, logger=None, seed=6, **kw)


def test_a_user_hook_runs_once_per_episode_and_its_state_survives_resume(tmp_path):
    full_hook = Counter()
    full = run(tmp_path, "full", episodes=2, hooks=[full_hook])
    assert full_hook.calls == 3 and full_hook.rewards == full.rewards

    first, second = Counter(), Counter()
    run(tmp_path, "part", episodes=1, hooks=[first, second])
    assert first.calls == second.calls == 2
    path = tmp_path / "part" / "checkpoint.pt"
    assert load_checkpoint(path)["hooks"]["Counter_2"]["calls"] == 2
    shutil.copytree(tmp_path / "part", tmp_path / "legacy")
    legacy = load_checkpoint(tmp_path / "legacy" / "checkpoint.pt")
    save_checkpoint(tmp_path / "legacy" / "checkpoint.pt",
                    {k: v for k, v in legacy.items() if k not in ("hooks", "format", "version")})
    legacy_hook = Counter()
    assert run(tmp_path, "legacy", episodes=2, resume=True, hooks=[legacy_hook]).rewards == full.rewards
    assert legacy_hook.calls == 1  # a checkpoint from before hook states were saved: the hook starts afresh
    resumed_hooks = [Counter(), Counter()]
    resumed = run(tmp_path, "part", episodes=2, resume=True, hooks=resumed_hooks)
    assert resumed.rewards == full.rewards
    assert [h.calls for h in resumed_hooks] == [3, 3] and resumed_hooks[0].rewards == full.rewards
    assert load_checkpoint(path)["hooks"]["Counter"] == {"calls": 3, "rewards": full.rewards}


def test_train_refuses_a_hook_that_is_not_a_trainer_hook(tmp_path):
    with pytest.raises(TypeError, match="TrainerHookBase"):
        run(tmp_path, "bad", episodes=0, hooks=[lambda batch: batch])
