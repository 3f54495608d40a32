"""Experiment I: acting upon imagination with pre-trained dynamics.

Loads a checkpoint written by the online trainer (model + replay buffer),
then runs one episode per (gate setting, seed) with a gated planner and
writes the appendix table's columns, the reward-vs-replanning-rate figure and
the trajectory-quality figure:

    python examples/exp1.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt \
        --out docs/results/exp1_cartpole --seeds 10 --workers 2

Finished (setting, seed) episodes are appended to ``<out>/episodes.jsonl``
(one whole line each, flushed); rerunning the command skips them, so an
interrupted sweep resumes, even after a crash in the middle of a line.
FSA's calibration is cached in ``<out>/fsa_calibration.pt`` and read back
through the library's safe loader.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import re
import time
from collections import defaultdict
from pathlib import Path

import torch
from tqdm import tqdm

from torchrl_aui.analysis import EXP1_COLUMNS, exp1_row, prediction_errors, skip_runs
from torchrl_aui.factory import make_planner
from torchrl_aui.gated import GatedPlanner
from torchrl_aui.gates import FSA
from torchrl_aui.gates.registry import gate_label, make_gate, parse_gate_spec
from torchrl_aui.io import append_jsonl, load_file, read_jsonl, save_file
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained
from torchrl_aui import keys as K

from paper_tables import PAPER, PAPER_COLUMNS, SWEEPS  # examples/paper_tables.py

PLANNER_FIELDS = {"plan_horizon", "population", "elites", "iterations", "alpha", "particles"}

_WORKER: dict = {}


def _load(checkpoint: str):
    if _WORKER.get("path") != checkpoint:
        task, preset, model, buffer = load_pretrained(checkpoint)
        _WORKER.update(path=checkpoint, task=task, preset=preset, model=model, buffer=buffer)
    return _WORKER


def calibrate_fsa(checkpoint: str, out: Path) -> Path:
    """FSA's step-0 error distribution from the pre-training replay buffer, saved to ``out``."""
    w = _load(checkpoint)
    data = w["buffer"]
    planned = data[w["preset"].task_horizon:]  # the random first episode is not what the planner sees
    gate = FSA(0.5).calibrate_from_model(w["model"], planned["observation"], planned["action"],
                                          planned["next", "observation"])
    return save_file(out / "fsa_calibration.pt", {"errors": gate.errors})


def load_fsa_errors(path: str | Path) -> torch.Tensor:
    """The cached FSA errors; a missing, corrupt or unsafe file raises ``LoadError`` naming it."""
    return load_file(path, what="FSA calibration", keys=["errors"])["errors"]


def parse_planner(text: str | None) -> dict:
    """``"population=400,particles=20"`` -> planner overrides of the checkpoint's preset."""
    if not text:
        return {}
    _, params = parse_gate_spec("planner:" + text)
    unknown = set(params) - PLANNER_FIELDS
    if unknown:
        raise ValueError(f"--planner: unknown field(s) {sorted(unknown)}; known: {sorted(PLANNER_FIELDS)}")
    return params


def run_episode(checkpoint: str, spec: str, seed: int, fsa_errors: str | None, planner_cfg: dict) -> dict:
    """One episode of the gated planner; returns its record (reward, replans, i, errors by plan step)."""
    torch.set_num_threads(1)
    w = _load(checkpoint)
    task, preset, model = w["task"], w["preset"].replace(**planner_cfg), w["model"]
    planner = make_planner(task, model, preset)
    gate = make_gate(spec)
    if isinstance(gate, FSA):
        gate.calibrate(load_fsa_errors(fsa_errors))
    policy = GatedPlanner(planner, gate)
    env = policy.prepare_env(make_env(task))
    env.set_seed(10_000 + seed)
    torch.manual_seed(seed)
    start = time.perf_counter()
    td = env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
    wall = time.perf_counter() - start
    replanned = td[K.GATE_REPLAN].reshape(-1).tolist()
    scores = [None if not math.isfinite(x) else float(f"{x:.4g}") for x in td[K.GATE_SCORE].reshape(-1).tolist()]
    err, step = prediction_errors(td)
    H = preset.plan_horizon
    err_sum = torch.zeros(H).index_add_(0, step, err)
    err_cnt = torch.zeros(H).index_add_(0, step, torch.ones_like(err))
    err_min = torch.full((H,), float("inf")).scatter_reduce_(0, step, err, "amin")
    runs = skip_runs(replanned)
    return {
        "spec": spec, "label": gate_label(spec), "seed": seed, "planner": planner_cfg,
        "reward": float(td["next", "reward"].sum()), "steps": len(replanned), "replans": int(sum(replanned)),
        "i": sum(runs) / len(runs), "wall": wall,
        "plan_time": policy.counters["plan_time"], "gate_time": policy.counters["gate_time"],
        "gate_model_rows": policy.counters["gate_model_rows"], "plan_model_rows": policy.counters["plan_model_rows"],
        "replanned": "".join("1" if x else "0" for x in replanned), "score": scores,
        "rewards": [round(x, 4) for x in td["next", "reward"].reshape(-1).tolist()],
        "err_sum": err_sum.tolist(), "err_cnt": err_cnt.tolist(),
        "err_min": [x if x != float("inf") else None for x in err_min.tolist()],
    }


def _star(args):
    return run_episode(*args)


def write_tables(records: list[dict], specs: list[str], out: Path, paper: dict) -> list[dict]:
    by_spec = defaultdict(list)
    for r in records:
        by_spec[r["spec"]].append(r)
    rows = []
    for spec in specs:
        if not by_spec.get(spec):
            continue
        row = {"Method": gate_label(spec), "seeds": len(by_spec[spec]), **exp1_row(by_spec[spec])}
        p = paper.get(row["Method"])
        row.update(dict(zip(PAPER_COLUMNS, p)) if p else {c: None for c in PAPER_COLUMNS})
        rows.append(row)
    cols = ["Method", "seeds", *EXP1_COLUMNS, *PAPER_COLUMNS]
    with open(out / "table.csv", "w") as f:
        f.write(",".join(cols) + "\n")
        for row in rows:
            f.write(",".join("" if row[c] is None else str(row[c]) for c in cols) + "\n")
    fmt = lambda v: "–" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(row[c]) for c in cols) + " |" for row in rows]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return rows


def plot(records: list[dict], rows: list[dict], out: Path, H: int, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    families = defaultdict(list)
    for row in rows:
        label = row["Method"]
        if label.startswith(("FUT", "BICHO")):  # one curve per look-ahead and option, over beta
            fam = re.sub(r"β[0-9.e+-]+", "", label)
        else:  # one curve per gate, over its parameter
            fam = re.match(r"[A-Za-z]+", label).group(0)
        families[fam].append(row)
    for fam, rs in families.items():
        rs = sorted(rs, key=lambda r: r["RcPer"])
        style = dict(marker="s", ls="--") if fam in ("NSKIP", "Baseline") else dict(marker="o")
        ax.errorbar([r["RcPer"] * 100 for r in rs], [r["Rw"] for r in rs], yerr=[r["RwSTD"] for r in rs],
                    label=fam, capsize=2, ms=4, **style)
    ax.set_xlabel("replanning rate [% of steps]")
    ax.set_ylabel("episode reward (mean ± std over seeds)")
    ax.set_title(title)
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "reward_vs_replanning.png", dpi=120)
    plt.close(fig)

    tot, cnt, mn = torch.zeros(H), torch.zeros(H), torch.full((H,), float("inf"))
    for r in records:
        if r["label"].startswith(("NSKIP", "Baseline")):
            tot += torch.tensor(r["err_sum"])
            cnt += torch.tensor(r["err_cnt"])
            mn = torch.minimum(mn, torch.tensor([float("inf") if x is None else x for x in r["err_min"]]))
    keep = cnt > 0
    k = torch.arange(H)[keep]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(k, (tot / cnt.clamp_min(1))[keep], marker="o", label="mean error")
    ax.plot(k, mn[keep], marker="v", label="min error")
    ax.axhline(float(tot[0] / cnt[0].clamp_min(1)), color="gray", ls="--", label="mean error at step 0")
    ax.set_xlabel("steps executed without replanning")
    ax.set_ylabel("||s - ŝ|| (N-Skip episodes)")
    ax.set_title("trajectory quality")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "trajectory_quality.png", dpi=120)
    plt.close(fig)

    scored = [r for r in records if r.get("score") and not r["label"].startswith(("NSKIP", "Baseline"))]
    if scored:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for label in dict.fromkeys(r["label"] for r in scored):
            by_age = defaultdict(list)
            for r in (r for r in scored if r["label"] == label):
                for age, score in zip(_ages(r["replanned"]), r["score"]):
                    if score is not None and age > 0:
                        by_age[age].append(score)
            mean = {a: sum(v) / len(v) for a, v in by_age.items() if len(v) >= 5}
            ages = sorted(a for a, m in mean.items() if m > 0)
            if ages:
                ax.plot(ages, [mean[a] for a in ages], marker=".", label=label)
        ax.set_yscale("log")
        ax.set_xlabel("age of the judged plan [steps since it was made]")
        ax.set_ylabel("mean gate score")
        ax.set_title("gate score against plan age (ages seen ≥ 5 times; replans included)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "gate_scores.png", dpi=120)
        plt.close(fig)


def _ages(replanned: str) -> list[int]:
    """At every step, the age of the plan the gate judged: steps since that plan was made.

    A replan step gets the age of the plan it dropped; step 0 (no plan yet) gets 0.
    """
    ages, age = [], None
    for flag in replanned:
        judged = 0 if age is None else age + 1
        ages.append(judged)
        age = 0 if flag == "1" else judged
    return ages


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--gates", nargs="+", default=None,
                   help="gate specs (default: the task's sweep in paper_tables.SWEEPS)")
    p.add_argument("--seeds", type=int, default=10, help="episodes per setting")
    p.add_argument("--first-seed", type=int, default=0,
                   help="seeds are first-seed .. first-seed + seeds - 1 (env seed 10000 + seed)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default="runs/exp1")
    p.add_argument("--planner", default=None,
                   help="planner sizes replacing the checkpoint preset's, e.g. population=400,iterations=5")
    args = p.parse_args(argv)
    planner_cfg = parse_planner(args.planner)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    w = _load(args.checkpoint)
    specs = args.gates or SWEEPS.get(w["task"].name)
    if not specs:
        raise SystemExit(f"no default sweep for task {w['task'].name!r}: pass --gates")
    for s in specs:
        make_gate(s)  # fail early on a bad spec
    fsa_path = out / "fsa_calibration.pt"
    if any(parse_gate_spec(s)[0] == "fsa" for s in specs):
        if not fsa_path.exists():
            calibrate_fsa(args.checkpoint, out)
        load_fsa_errors(fsa_path)  # a bad cache fails here, before any episode
    log = out / "episodes.jsonl"
    records = read_jsonl(log, what="sweep log")
    mixed = {json.dumps(r.get("planner", {}), sort_keys=True) for r in records} - {json.dumps(planner_cfg, sort_keys=True)}
    if mixed:
        raise SystemExit(f"{log} holds episodes of another planner config ({', '.join(sorted(mixed))}); "
                         f"use another --out for --planner {args.planner or '(preset)'}")
    done = {(r["spec"], r["seed"]) for r in records}
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    todo = [(args.checkpoint, s, seed, str(fsa_path), planner_cfg) for s in specs for seed in seeds
            if (s, seed) not in done]
    with tqdm(total=len(todo), desc="exp1 episodes") as bar:
        if args.workers > 1:
            pool = mp.get_context("spawn").Pool(args.workers)
            results = pool.imap_unordered(_star, todo)
        else:
            pool, results = None, map(_star, todo)
        for rec in results:
            records.append(rec)
            append_jsonl(log, rec)
            bar.set_postfix_str(f"{rec['label']} seed {rec['seed']}: {rec['reward']:.1f}, {rec['replans']} replans")
            bar.update()
        if pool is not None:
            pool.close()
            pool.join()
    rows = write_tables(records, specs, out, PAPER.get(w["task"].name, {}))
    sizes = ", ".join(f"{k} {v}" for k, v in planner_cfg.items()) or "preset planner"
    plot(records, rows, out, w["preset"].plan_horizon, f"Experiment I, {w['task'].name}\n({sizes})")
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
