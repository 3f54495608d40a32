"""The HalfCheetah planner with the true dynamics in place of the learned model: does the planner flip the cheetah?

    python benchmarks/halfcheetah_true_model.py --preset icem_clamp --seeds 30000 30001 30002 --steps 300 \\
        --out docs/results/halfcheetah/true_model.csv
    python benchmarks/halfcheetah_true_model.py --checkpoint runs/halfcheetah_clamp/seed0/checkpoint.pt \\
        --seeds 30000 30001 30002 --steps 300 --out docs/results/halfcheetah/true_model.csv

Every trained HalfCheetah run here ends on its back (``benchmarks/halfcheetah.py``
counts the steps with ``cos(rooty) < 0``). This separates the planner from the
model: the same planner plans at every step, each imagined step computed by
MuJoCo itself (``mujoco.rollout`` from the state the observation names, the
x position set to 0, which the dynamics do not depend on), so that every
rollout is exact. If it flips the cheetah too, the flip is what this planner
does with PETS' reward and horizon, and no model can remove it. With
``--checkpoint`` the same planner (the checkpoint's preset) plans with that
checkpoint's learned model instead, on the same env and torch seeds. Each
``--set`` changes the planner (e.g. ``population=400``); each row of the CSV is
one real episode: the reward, the share of its steps on its back, the first
such step and the episode's wall time.
"""
from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
import torch
from mujoco import rollout

from torchrl_aui.experiments.diagnostics import pets_episode
from torchrl_aui.experiments.options import parse_overrides
from torchrl_aui.factory import make_model
from torchrl_aui.io import append_csv
from torchrl_aui.tasks import get_task
from torchrl_aui.tasks.halfcheetah import PetsHalfCheetahEnv, upside_down
from torchrl_aui.training import load_pretrained

FIELDS = ("model", "preset", "overrides", "seed", "steps", "reward", "upside_down", "flip_step", "seconds")


class TrueDynamics:
    """``predict(obs, action) -> (next obs, 0)`` of the PETS HalfCheetah, exactly, for batches ``[..., 18]``."""

    def __init__(self):
        self.env = PetsHalfCheetahEnv()
        self.model = self.env.model
        self.data = mujoco.MjData(self.model)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.nq, self.nv = self.model.nq, self.model.nv
        self.frames = self.env.frame_skip

    def step(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The next observations of ``obs [rows, 18]`` under ``action [rows, 6]``."""
        init = np.zeros((obs.shape[0], mujoco.mj_stateSize(self.model, self.spec)))
        init[:, 2:1 + self.nq] = obs[:, 1:9]  # [time, x, qpos[1:], qvel]; x stays 0
        init[:, 1 + self.nq:1 + self.nq + self.nv] = obs[:, 9:]
        ctrl = np.repeat(np.clip(action, -1.0, 1.0)[:, None], self.frames, axis=1)
        state, _ = rollout.rollout(self.model, self.data, init, ctrl)
        last = state[:, -1]
        velocity = last[:, 1] / self.env.dt
        return np.concatenate([velocity[:, None], last[:, 2:1 + self.nq + self.nv]], axis=1)

    def predict(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The planner's model call: ``obs [E, rows, 18]``; every member is the same exact model."""
        first = self.step(obs[0].double().numpy(), action[0].double().numpy())
        loc = torch.from_numpy(first).to(obs.dtype).expand_as(obs)
        return loc, torch.zeros_like(loc)


def episode(preset_name: str, overrides: dict, seed: int, steps: int, checkpoint: str | None = None) -> dict:
    """One real episode of the planner replanning at every step, with :class:`TrueDynamics` or a checkpoint's model."""
    task = get_task("pets_halfcheetah")
    if checkpoint is None:
        preset = task.preset(preset_name).replace(**overrides)
        model = make_model(task, preset).eval()
        model.predict = TrueDynamics().predict
    else:
        task, preset, model, _ = load_pretrained(checkpoint)
        preset, preset_name = preset.replace(**overrides), "checkpoint"
    start = time.perf_counter()
    td = pets_episode(task, model, preset, seed, steps)
    back = upside_down(td["next", "observation"])
    changes = " ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    return {"model": checkpoint or "true dynamics", "preset": preset_name, "overrides": changes, "seed": seed,
            "steps": int(td.shape[0]), "reward": float(td["next", "reward"].sum()),
            "upside_down": float(back.float().mean()),
            "flip_step": int(back.nonzero()[0, 0]) if bool(back.any()) else -1,
            "seconds": time.perf_counter() - start}


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="icem_clamp", help="a pets_halfcheetah preset (its planner sizes)")
    p.add_argument("--checkpoint", default=None, help="plan with this checkpoint's model (and preset) instead")
    p.add_argument("--set", dest="sets", nargs="*", default=[], metavar="KEY=VALUE", help="planner fields to replace")
    p.add_argument("--seeds", nargs="+", type=int, default=[30000, 30001, 30002])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", default=None, help="CSV to append the rows to (default: print only)")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    overrides = parse_overrides(args.sets)
    rows = []
    for seed in args.seeds:
        rows.append(episode(args.preset, overrides, seed, args.steps, args.checkpoint))
        print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in rows[-1].items()),
              flush=True)
    if args.out:
        append_csv(args.out, rows, FIELDS)
    return rows


if __name__ == "__main__":
    main()
