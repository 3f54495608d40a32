"""Does ``torch.compile`` of the imagined rollout pay for itself? Compile time against steady-state gain.

For each preset of a task, on one freshly initialised ensemble, this
compiles with ``torch.compile`` (``dynamic=False``, so each shape is its own
graph) one of two targets:

* ``predict``: the ensemble's one-step prediction (input standardisation,
  the batched MLP, the log-variance bounds, the post-processing);
* ``rollout``: the whole H-step TS-inf rollout inside
  :func:`~torchrl_aui.planners.imagine`, its loop unrolled, particle
  noise included (``fallback_random``, so eager's generator draws it);

and measures, in one process:

* ``eager``, ``compiled``: the planner's plan time (CPU time, medians of
  ``--reps`` plans, the two interleaved, warm-started as in an episode);
* ``compile cold``: the extra wall time of the first compiled plan over a
  steady one, with an empty inductor cache (a fresh
  ``TORCHINDUCTOR_CACHE_DIR``). Wall time, because inductor compiles its
  C++ kernels in worker processes that this process's CPU time misses;
* ``compile warm``: the same after ``torch._dynamo.reset()``, when the
  compiled kernels are on disk (what the next run on the same machine pays);
* ``graphs``: how many graphs one plan compiles (one per distinct shape);
* ``max rel diff``: the largest relative difference between eager and
  compiled candidate returns of one fixed set of candidates, same noise;
* the net gain of a run of 1 and of ``--episodes`` episodes of
  ``task_horizon`` plans: ``plans * (eager - compiled) - compile``, cold
  and warm. A gated run compiles the gate's re-projection shapes too and
  plans fewer times, so its net is lower than the baseline's.

Example:
    python benchmarks/compile.py --presets cpu large --reps 20 --json docs/results/compile_cartpole.json
"""
from __future__ import annotations

import os
import tempfile

os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="aui_inductor_"))

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torch._dynamo.utils import counters  # noqa: E402

import torch._inductor.config  # noqa: E402
from torchrl_aui.factory import make_model, make_planner  # noqa: E402
from torchrl_aui.planners import imagine  # noqa: E402

_imagine_module = importlib.import_module("torchrl_aui.planners.imagine")
# the rollout draws its particle noise inside the compiled graph: eager's generator keeps the two comparable
torch._inductor.config.fallback_random = True
from torchrl_aui.tasks.task import get_task  # noqa: E402


def _timed(fn) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


class _Target:
    """One compile target: ``predict`` (the ensemble's one-step prediction) or ``rollout`` (the whole
    H-step TS-inf rollout of :func:`~torchrl_aui.planners.imagine`, the loop unrolled)."""

    def __init__(self, what: str, model):
        self.what, self.model = what, model
        self.eager = model.predict if what == "predict" else _imagine_module._rollout

    def use(self, fn) -> None:
        """Routes the target through ``fn`` (``None``: back to eager)."""
        if self.what == "predict":
            if fn is None:
                self.model.__dict__.pop("predict", None)
            else:
                self.model.predict = fn
        else:
            _imagine_module._rollout = self.eager if fn is None else fn

    def compile(self):
        return torch.compile(self.eager, dynamic=False)


def returns_gap(task, target: _Target, compiled, preset, seed: int) -> float:
    """Max relative gap of eager and compiled returns of the same candidates and noise."""
    g = torch.Generator().manual_seed(seed)
    obs = 0.1 * torch.randn(1, task.obs_dim, generator=g)
    low, high = task.action_bounds()
    acts = low + (high - low) * torch.rand(1, preset.population, preset.plan_horizon, task.action_dim, generator=g)
    out = []
    for fn in (None, compiled):
        target.use(fn)
        torch.manual_seed(seed)
        with torch.no_grad():
            out.append(imagine(target.model, task.reward_fn, obs, acts, preset.particles).returns)
    target.use(None)
    eager, comp = out
    return float(((comp - eager).abs() / eager.abs().clamp_min(1e-6)).max())


def bench_preset(task, preset_name: str, what: str, reps: int, episodes: int, seed: int) -> dict:
    preset = task.preset(preset_name)
    torch.manual_seed(seed)
    model = make_model(task, preset)
    planner = make_planner(task, model, preset)
    td = planner(TensorDict({"observation": 0.1 * torch.randn(task.obs_dim)}, []))
    target = _Target(what, model)
    plan = lambda: planner(td.clone())  # noqa: E731
    torch._dynamo.reset()
    graphs0 = counters["stats"]["unique_graphs"]
    compiled = target.compile()
    target.use(compiled)
    cold_first = _timed(plan)[0]
    graphs = counters["stats"]["unique_graphs"] - graphs0
    times = {"eager": [], "compiled": []}
    walls = {"eager": [], "compiled": []}
    for rep in range(reps):
        for name in (("eager", "compiled") if rep % 2 else ("compiled", "eager")):
            target.use(compiled if name == "compiled" else None)
            wall, cpu = _timed(plan)
            times[name].append(cpu)
            walls[name].append(wall)
    med = {name: statistics.median(t) for name, t in times.items()}
    med_wall = {name: statistics.median(t) for name, t in walls.items()}
    torch._dynamo.reset()
    compiled = target.compile()
    target.use(compiled)
    warm_first = _timed(plan)[0]
    target.use(None)
    gain = med["eager"] - med["compiled"]
    compile_s = {"cold": cold_first - med_wall["compiled"], "warm": warm_first - med_wall["compiled"]}
    plans = preset.task_horizon
    result = {
        "preset": preset_name,
        "target": what,
        "sizes": {"population": preset.population, "iterations": preset.iterations, "particles": preset.particles,
                  "horizon": preset.plan_horizon, "hidden": preset.hidden, "layers": preset.num_layers,
                  "planner": preset.planner},
        "graphs": graphs,
        "reps": reps,
        "median_cpu_s": med,
        "median_wall_s": med_wall,
        "times_cpu_s": times,
        "speedup": med["eager"] / med["compiled"],
        "compile_s": compile_s,
        "break_even_plans": {k: (v / gain if gain > 0 else None) for k, v in compile_s.items()},
        "net_gain_s": {f"{n}_episodes_{k}": n * plans * gain - v for n in (1, episodes) for k, v in compile_s.items()},
        "max_rel_returns_diff": returns_gap(task, target, compiled, preset, seed),
    }
    torch._dynamo.reset()
    return result


def _fmt(results: list[dict], episodes: int) -> str:
    head = ("| preset | target | graphs | eager (s/plan) | compiled (s/plan) | speedup | compile cold / warm (s) "
            f"| net, 1 episode, cold / warm (s) | net, {episodes} episodes, cold / warm (s) | max rel diff |")
    lines = [head, "|" + "---|" * 10]
    for r in results:
        n = r["net_gain_s"]
        lines.append(
            f"| {r['preset']} | {r['target']} | {r['graphs']} | {r['median_cpu_s']['eager']:.4f} | {r['median_cpu_s']['compiled']:.4f} "
            f"| {r['speedup']:.3f} | {r['compile_s']['cold']:.1f} / {r['compile_s']['warm']:.1f} "
            f"| {n['1_episodes_cold']:+.1f} / {n['1_episodes_warm']:+.1f} "
            f"| {n[f'{episodes}_episodes_cold']:+.1f} / {n[f'{episodes}_episodes_warm']:+.1f} "
            f"| {r['max_rel_returns_diff']:.1e} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="pets_cartpole")
    parser.add_argument("--presets", nargs="+", default=["cpu", "large"])
    parser.add_argument("--targets", nargs="+", default=["predict", "rollout"], choices=["predict", "rollout"],
                        help="what is compiled (default both)")
    parser.add_argument("--reps", type=int, default=20, help="timed plans per mode (default 20)")
    parser.add_argument("--episodes", type=int, default=15, help="run length for the second net figure (default 15)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="also write the results to this file")
    return parser


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(args.threads)
    task = get_task(args.task)
    results = []
    for name in args.presets:
        for what in args.targets:
            results.append(bench_preset(task, name, what, args.reps, args.episodes, args.seed))
    print(_fmt(results, args.episodes))
    print(f"torch {torch.__version__}, {args.threads} thread(s), load average {os.getloadavg()}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "torch": torch.__version__, "threads": args.threads,
                       "load_average": os.getloadavg(), "results": results}, f, indent=2)
    return results


if __name__ == "__main__":
    main()
