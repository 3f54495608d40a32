"""Plan latency of the fused PETS planner against its matmul floor and TorchRL's stock CEM.

For each preset of a task, on one freshly initialised ensemble, this times in
one interleaved loop (medians over repetitions, after warm-up):

* ``ours``: :class:`torchrl_aui.planners.CEMPlanner` forward on one
  observation, with the previous plan in the tensordict (warm start, as in an
  episode). It includes the extra statistics rollout the planner writes.
* ``floor``: the same :meth:`ProbabilisticEnsemble.raw` calls, on the same
  ``[E, rows, in_dim]`` features, that one planner call makes (recorded
  from the untimed first call): the cost of the ensemble forwards alone.
* ``icem``: :class:`torchrl_aui.planners.ICEMPlanner` with the sizes of
  ``--icem-set`` (default: the ``icem_large`` sizes of
  benchmarks/icem_vs_cem.py, population 100 decaying by 1.25 over 3
  iterations, 10 elites) at the preset's particles and horizon, warm-started
  like ours (previous plan and elites in the tensordict). Its model FLOPs per
  plan, and ours, are printed beside the times.
* ``stock``: ``torchrl.modules.CEMPlanner`` over the same
  :class:`~torchrl_aui.planners.EnsembleModelEnv` (particles in the
  observation) with the same population, elites, horizon, iterations and
  particles, run under ``torch.no_grad()``.

It prints the table, ``floor / ours`` (the share of our plan spent in
ensemble forwards) and ``stock / ours`` (our speedup), both as ratios of
medians and as medians of per-repetition ratios, for wall-clock and process
CPU time (the latter is less disturbed by other processes on a shared
machine; with ``--threads`` above 1 it sums over threads). The targets
(``FORWARD_FRACTION_TARGETS`` and ``stock / ours > 1``) are judged on CPU
time.

Before timing it checks, on small sizes, that the stock planner optimises
the same objective as ours (near-deterministic model: the env rollout's
return equals :func:`~torchrl_aui.planners.imagine`'s) and that both planners
find the optimum of a toy reward.

Example:
    python benchmarks/planner.py --presets cpu paper --json /tmp/planner.json
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.modules import CEMPlanner as StockCEMPlanner

from torchrl_aui.factory import make_model, make_planner
from torchrl_aui.planners import CEMPlanner, EnsembleModelEnv, imagine
from torchrl_aui.experiments.options import PLANNER_FIELDS, parse_overrides
from torchrl_aui.planners import ensemble_planner as base_module
from torchrl_aui.tasks.task import get_task

DEFAULT_REPS = {"cpu": 15, "paper": 2}
ICEM_SIZES = {"planner": "icem", "population": 100, "elites": 10, "iterations": 3, "decay": 1.25,
              "keep_elites": 0.3, "noise_beta": 2.0}
FORWARD_FRACTION_TARGETS = {"cpu": 0.70, "paper": 0.85}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device="cpu"):
    _sync(device)
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    _sync(device)
    return out, time.perf_counter() - wall, time.process_time() - cpu


def record_raw_inputs(planner: CEMPlanner, td: TensorDict) -> tuple[TensorDict, list[torch.Tensor]]:
    """Runs ``planner(td)`` once; returns its output and a copy of every ``model.raw`` input."""
    model = planner.model
    inputs = []
    method = model.raw

    def recorder(features):
        inputs.append(features.clone())
        return method(features)

    model.raw = recorder
    try:
        out = planner(td)
    finally:
        del model.raw
    return out, inputs


def _floor_fn(model, inputs):
    @torch.no_grad()
    def run():
        for x in inputs:
            model.raw(x)

    return run


class _Replay:
    """Policy writing ``actions[:, t]`` at its ``t``-th call."""

    def __init__(self, actions: torch.Tensor):
        self.actions = actions
        self.t = 0

    def __call__(self, tensordict):
        tensordict.set("action", self.actions[:, self.t])
        self.t += 1
        return tensordict


def check_same_objective(task, preset, seed: int) -> float:
    """Max relative gap between the env rollout's and ``imagine``'s returns, noise switched off.

    Uses the preset's ensemble size and particles, smaller nets and 8 candidates.
    """
    torch.manual_seed(seed)
    model = make_model(task, preset.replace(hidden=32))
    with torch.no_grad():
        model.max_logvar.fill_(-40.0)
        model.min_logvar.fill_(-50.0)
    low, high = task.action_bounds()
    env = EnsembleModelEnv(model, task.reward_fn, low, high, particles=preset.particles)
    K, H = 8, preset.plan_horizon
    obs = 0.1 * torch.randn(task.obs_dim)
    actions = low + (high - low) * torch.rand(K, H, task.action_dim)
    with torch.no_grad():
        ours = imagine(model, task.reward_fn, obs[None], actions[None], preset.particles).returns[0]
        td = env.reset(TensorDict({"observation": obs}, [])).expand(K).clone()
        rollout = env.rollout(
            H, _Replay(actions), auto_reset=False, tensordict=td, break_when_any_done=False
        )
    theirs = rollout["next", "reward"].sum(1).squeeze(-1)
    return float(((ours - theirs).abs() / theirs.abs().clamp_min(1e-6)).max())


def check_toy_optimum(task, preset, seed: int) -> dict:
    """Both planners' first action for reward ``-|a - target|^2`` (target inside the bounds)."""
    torch.manual_seed(seed)
    model = make_model(task, preset.replace(hidden=32))
    low, high = task.action_bounds()
    target = low + 0.7 * (high - low)

    def reward(obs, action, next_obs):
        return -(action - target).square().sum(-1)

    env = EnsembleModelEnv(model, reward, low, high, particles=preset.particles)
    pop, elites, iters, H = 200, 20, 8, 5
    ours = CEMPlanner(env, H, pop, elites, iters)
    stock = StockCEMPlanner(env, H, iters, pop, elites)
    obs = 0.1 * torch.randn(task.obs_dim)
    with torch.no_grad():
        a_ours = ours(TensorDict({"observation": obs}, []))["action"]
        a_stock = stock(env.reset(TensorDict({"observation": obs}, [])))["action"]
    return {
        "target": target.tolist(),
        "ours": a_ours.tolist(),
        "stock": a_stock.tolist(),
        "max_error": float(torch.maximum((a_ours - target).abs(), (a_stock - target).abs()).max()),
    }


def breakdown(planner: CEMPlanner, td: TensorDict, reps: int) -> dict:
    """Process-CPU seconds per plan in each layer of ``planner(td)``, exclusive of the layers below.

    ``raw``: ensemble forwards; ``predict``: the rest of ``model.predict``
    (task pre/post-processing, ``exp``); ``imagine``: the rest of the rollout
    loop (noise, reward, returns, statistics); ``cem``: sampling and elite
    updates; ``forward``: key writes and projection. The wrappers add a
    little time of their own.
    """
    acc = dict.fromkeys(["raw", "predict", "imagine", "cem", "write_imagination", "total"], 0.0)
    model = planner.model

    def wrap(name, fn):
        def timed(*args, **kwargs):
            start = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[name] += time.process_time() - start

        return timed

    saved = base_module.imagine
    model.raw, model.predict = wrap("raw", model.raw), wrap("predict", model.predict)
    planner.optimise = wrap("cem", planner.optimise)
    planner.write_imagination = wrap("write_imagination", planner.write_imagination)
    base_module.imagine = wrap("imagine", saved)
    try:
        for _ in range(reps):
            wrap("total", planner)(td.clone())
    finally:
        base_module.imagine = saved
        del model.raw, model.predict, planner.optimise, planner.write_imagination
    per = {k: v / reps for k, v in acc.items()}
    return {
        "raw": per["raw"],
        "predict": per["predict"] - per["raw"],
        "imagine": per["imagine"] - per["predict"],
        "cem": per["cem"] + per["write_imagination"] - per["imagine"],
        "forward": per["total"] - per["cem"] - per["write_imagination"],
        "total": per["total"],
    }


def _flops_per_plan(planner, td: TensorDict) -> int:
    """Model FLOPs of one warm-started call ``planner(td)`` (its counters, restored after)."""
    saved = dict(planner.counters)
    planner.reset_counters()
    planner(td.clone())
    flops = planner.counters["flops"]
    planner.counters = saved
    return flops


def bench_preset(task, preset_name: str, reps: int, warmup: int, seed: int, stock: bool,
                 breakdown_reps: int = 0, icem_sizes: dict | None = None, device="cpu") -> dict:
    """Interleaved timings of ours, floor, icem and stock for one preset (no icem when ``icem_sizes`` is None)."""
    preset = task.preset(preset_name)
    torch.manual_seed(seed)
    model = make_model(task, preset, device=device)
    planner = make_planner(task, model, preset)
    env = planner.env
    obs = 0.1 * torch.randn(task.obs_dim, device=device)
    td, inputs = record_raw_inputs(planner, TensorDict({"observation": obs}, []))
    shapes = [x.shape for x in inputs]
    floor = _floor_fn(model, inputs)
    runs = {"ours": lambda: planner(td.clone()), "floor": floor}
    flops = {"ours": _flops_per_plan(planner, td)}
    if icem_sizes is not None:
        icem = make_planner(task, model, preset, **icem_sizes)
        icem_td = icem(TensorDict({"observation": obs}, []))
        runs["icem"] = lambda: icem(icem_td.clone())
        flops["icem"] = _flops_per_plan(icem, icem_td)
    if stock:
        stock_planner = StockCEMPlanner(
            env, preset.plan_horizon, preset.iterations, preset.population, preset.elites
        )
        stock_td = env.reset(TensorDict({"observation": obs}, []))

        @torch.no_grad()
        def run_stock():
            return stock_planner(stock_td.clone())

        runs["stock"] = run_stock
    times = {name: {"wall": [], "cpu": []} for name in runs}
    actions = {name: [] for name in ("ours", "icem", "stock") if name in runs}
    names = list(runs)
    for rep in range(warmup + reps):
        for name in names[rep % len(names):] + names[: rep % len(names)]:
            out, wall, cpu = _timed(runs[name], device)
            if rep >= warmup:
                times[name]["wall"].append(wall)
                times[name]["cpu"].append(cpu)
            if name in actions:
                actions[name].append(out["action"].clone())
    low, high = (b.to(device) for b in task.action_bounds())
    for name, acts in actions.items():
        for a in acts:
            if not (torch.isfinite(a).all() and (a >= low).all() and (a <= high).all()):
                raise RuntimeError(f"{name} planner produced an invalid action {a.tolist()}")
    rows = sorted({tuple(s) for s in shapes}, key=lambda s: -s[1])
    result = {
        "preset": preset_name,
        "device": str(device),
        "sizes": {
            "population": preset.population, "elites": preset.elites,
            "iterations": preset.iterations, "particles": preset.particles,
            "horizon": preset.plan_horizon, "ensemble": preset.ensemble_size,
            "hidden": preset.hidden, "layers": preset.num_layers,
        },
        "raw_calls": len(shapes),
        "raw_shapes": {str(list(s)): sum(tuple(x) == s for x in shapes) for s in rows},
        "reps": reps,
        "warmup": warmup,
        "times": times,
        "actions": {k: [a.tolist() for a in v] for k, v in actions.items()},
        "flops_per_plan": flops,
        "icem_sizes": icem_sizes,
    }
    if breakdown_reps:
        result["breakdown_cpu"] = breakdown(planner, td, breakdown_reps)
    for clock in ("wall", "cpu"):
        med = {name: statistics.median(t[clock]) for name, t in times.items()}
        result[f"median_{clock}"] = med
        paired = [f / o for f, o in zip(times["floor"][clock], times["ours"][clock])]
        result[f"forward_fraction_{clock}"] = med["floor"] / med["ours"]
        result[f"forward_fraction_{clock}_paired"] = statistics.median(paired)
        if stock:
            paired = [s / o for s, o in zip(times["stock"][clock], times["ours"][clock])]
            result[f"speedup_{clock}"] = med["stock"] / med["ours"]
            result[f"speedup_{clock}_paired"] = statistics.median(paired)
        if "icem" in times:
            paired = [i / o for i, o in zip(times["icem"][clock], times["ours"][clock])]
            result[f"icem_time_ratio_{clock}"] = med["icem"] / med["ours"]
            result[f"icem_time_ratio_{clock}_paired"] = statistics.median(paired)
    target = FORWARD_FRACTION_TARGETS.get(preset_name)
    result["targets"] = {
        "forward_fraction": target,
        "forward_fraction_met": None if target is None else result["forward_fraction_cpu"] >= target,
        "faster_than_stock_met": result["speedup_cpu"] > 1.0 if stock else None,
    }
    return result


def _fmt_table(results: list[dict]) -> str:
    lines = [
        "| preset | clock | ours (s) | floor (s) | icem (s) | stock (s) | floor/ours | icem/ours | stock/ours |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for clock in ("wall", "cpu"):
            med, t = r[f"median_{clock}"], r["times"]

            def cell(name):
                if name not in med:
                    return "-"
                return f"{med[name]:.4g} [{min(t[name][clock]):.4g}-{max(t[name][clock]):.4g}]"

            frac = f"{r[f'forward_fraction_{clock}']:.1%} ({r[f'forward_fraction_{clock}_paired']:.1%})"
            speed = (
                f"{r[f'speedup_{clock}']:.2f}x ({r[f'speedup_{clock}_paired']:.2f}x)"
                if f"speedup_{clock}" in r else "-"
            )
            icem = (
                f"{r[f'icem_time_ratio_{clock}']:.2f} ({r[f'icem_time_ratio_{clock}_paired']:.2f})"
                if f"icem_time_ratio_{clock}" in r else "-"
            )
            lines.append(
                f"| {r['preset']} | {clock} | {cell('ours')} | {cell('floor')} | {cell('icem')} | {cell('stock')} "
                f"| {frac} | {icem} | {speed} |"
            )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="pets_cartpole")
    parser.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--reps", type=int, default=None,
                        help=f"timed repetitions per preset (default {DEFAULT_REPS}, else 5)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-stock", action="store_true", help="skip TorchRL's CEMPlanner")
    parser.add_argument("--no-check", action="store_true", help="skip the stock-planner checks")
    parser.add_argument("--no-icem", action="store_true", help="skip the iCEM planner")
    parser.add_argument("--icem-set", nargs="*", default=[], metavar="KEY=VALUE",
                        help=f"iCEM fields replacing {ICEM_SIZES} (of {', '.join(PLANNER_FIELDS)})")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time where our plan's time goes (as many plans as --reps)")
    parser.add_argument("--device", default="cpu",
                        help="where the ensemble and planners run (default cpu; on cuda the clocks synchronise "
                             "the device, and CPU time measures the host only)")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    return parser


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    task = get_task(args.task)
    info = {
        "task": args.task,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": f"{_cpu_model()}, {os.cpu_count()} cores",
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "device": args.device,
        "device_name": (torch.cuda.get_device_name(args.device) if torch.device(args.device).type == "cuda"
                        else _cpu_model()),
        "loadavg_start": os.getloadavg(),
    }
    checks = {}
    if not args.no_check and not args.no_stock:
        preset = task.preset(args.presets[0])
        checks["objective_rel_gap"] = check_same_objective(task, preset, args.seed)
        checks["toy_optimum"] = check_toy_optimum(task, preset, args.seed)
        print(f"check: env rollout vs imagine, max relative return gap "
              f"{checks['objective_rel_gap']:.2e}")
        toy = checks["toy_optimum"]
        print(f"check: toy optimum {toy['target']}: ours {toy['ours']}, stock {toy['stock']}")
    results = []
    for name in args.presets:
        reps = args.reps if args.reps is not None else DEFAULT_REPS.get(name, 5)
        icem_sizes = None if args.no_icem else {**ICEM_SIZES, **parse_overrides(args.icem_set, PLANNER_FIELDS)}
        r = bench_preset(task, name, reps, args.warmup, args.seed, not args.no_stock,
                         reps if args.breakdown else 0, icem_sizes, device=args.device)
        results.append(r)
        print(f"{name}: {r['sizes']}, {r['raw_calls']} raw calls {r['raw_shapes']}")
        f = r["flops_per_plan"]
        print(f"{name}: model FLOPs per plan: ours {f['ours']:.3g}" + (
            f", icem {f['icem']:.3g} ({f['icem'] / f['ours']:.3f} of ours; {r['icem_sizes']})" if "icem" in f else ""))
        if "breakdown_cpu" in r:
            b = r["breakdown_cpu"]
            print(f"{name}: breakdown (CPU time per plan): " + ", ".join(
                f"{k} {1e3 * v:.1f} ms ({v / b['total']:.1%})" for k, v in b.items() if k != "total"
            ) + f"; total {1e3 * b['total']:.1f} ms")
            print(f"{name}: ensemble forwards inside the plan: {b['raw'] / b['total']:.1%} of it")
        if not args.no_stock:
            print(f"{name}: action of the last timed call: ours {r['actions']['ours'][-1]}, "
                  f"stock {r['actions']['stock'][-1]}")
    info["loadavg_end"] = os.getloadavg()
    print(_fmt_table(results))
    print("cells: median [min-max]; ratios: of medians (median of per-repetition ratios)")
    for r in results:
        t = r["targets"]
        if t["forward_fraction"] is not None:
            print(f"target {r['preset']}: floor/ours >= {t['forward_fraction']:.0%} (CPU time): "
                  f"{'met' if t['forward_fraction_met'] else 'missed'}")
        if t["faster_than_stock_met"] is not None:
            print(f"target {r['preset']}: faster than stock (CPU time): "
                  f"{'met' if t['faster_than_stock_met'] else 'missed'}")
    print(f"load average start {info['loadavg_start']}, end {info['loadavg_end']}")
    out = {"info": info, "checks": checks, "results": results}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
