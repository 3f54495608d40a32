"""Experiment I: acting upon imagination with pre-trained dynamics.

Loads a checkpoint written by the online trainer (model + replay buffer),
then runs one episode per (gate setting, seed) with a gated planner and
writes the appendix table's columns, the reward-vs-replanning-rate figure and
the trajectory-quality figure:

    python examples/exp1.py --checkpoint runs/learning_cartpole/seed0/checkpoint.pt \
        --out docs/results/exp1_cartpole --seeds 10 --workers 2

Finished (setting, seed) episodes are appended to ``<out>/episodes.jsonl``;
rerunning the command skips them, so an interrupted sweep resumes.
"""
from __future__ import annotations

import argparse
import json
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
from torchrl_aui.tasks import make_env
from torchrl_aui.training import load_pretrained
from torchrl_aui import keys as K

CARTPOLE_SWEEP = (
    ["baseline"] + [f"nskip:n={n}" for n in (1, 2, 3, 5, 7, 9)]
    + [f"fsa:c={c}" for c in (0.5, 0.9, 0.99)]
    + [f"cb:c={c}" for c in (0.5, 1.0, 1.75)]
    + [f"fut:beta={b},lookahead=1" for b in (0.15, 0.8, 2, 4, 16)]
    + [f"bicho:beta={b},lookahead=10" for b in (1, 4, 16, 64)]
)

# Appendix table "CP" of the paper (pre-trained dynamics, PETS full size, 10 runs).
PAPER_CP = {
    "Baseline": (178.83, 0.41, 200.00, 1.00, 0.00), "NSKIP1": (178.20, 0.84, 100.00, 0.50, 0.99),
    "NSKIP2": (177.47, 0.90, 67.00, 0.34, 1.97), "NSKIP3": (175.91, 2.72, 50.00, 0.25, 2.94),
    "NSKIP5": (174.26, 4.74, 34.00, 0.17, 4.85), "NSKIP7": (163.60, 4.70, 25.00, 0.12, 6.72),
    "NSKIP9": (129.26, 35.15, 20.00, 0.10, 8.55), "FSA0.25": (178.87, 0.66, 154.60, 0.77, 1.10),
    "FSA0.50": (179.00, 0.57, 130.50, 0.65, 1.25), "FSA0.99": (172.57, 5.24, 27.60, 0.14, 6.23),
    "CB0.50": (178.30, 1.14, 76.50, 0.38, 2.77), "CB1.00": (114.16, 34.08, 25.80, 0.13, 9.27),
    "CB1.75": (74.17, 26.98, 15.80, 0.08, 14.43), "FUT01β0.05": (178.61, 0.64, 167.30, 0.84, 0.97),
    "FUT01β0.15": (178.45, 0.54, 104.80, 0.52, 1.04), "FUT01β0.8": (177.08, 0.81, 67.50, 0.34, 1.95),
    "FUT01β2": (177.19, 0.75, 50.80, 0.25, 2.91), "FUT01β4": (175.47, 4.03, 40.00, 0.20, 3.94),
    "FUT01β64": (82.46, 34.04, 16.40, 0.08, 10.92), "BICHO10β0.2": (178.81, 0.55, 156.30, 0.78, 0.98),
    "BICHO10β32": (177.71, 0.89, 83.90, 0.42, 1.70), "BICHO10β128": (177.78, 0.50, 44.40, 0.22, 3.79),
    "BICHO20β1": (177.60, 0.73, 40.20, 0.20, 4.07), "BICHO20β8": (177.02, 0.83, 26.00, 0.13, 6.48),
    "BICHO20β64": (172.28, 7.54, 18.30, 0.09, 9.70),
}
PAPER_COLUMNS = ("paper Rw", "paper RwSTD", "paper Rc", "paper RcPer", "paper i")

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
    path = out / "fsa_calibration.pt"
    torch.save({"errors": gate.errors}, path)
    return path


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
        gate.calibrate(torch.load(fsa_errors, weights_only=True)["errors"])
    policy = GatedPlanner(planner, gate)
    env = policy.prepare_env(make_env(task))
    env.set_seed(10_000 + seed)
    torch.manual_seed(seed)
    start = time.perf_counter()
    td = env.rollout(preset.task_horizon, policy=policy, break_when_any_done=True)
    wall = time.perf_counter() - start
    replanned = td[K.GATE_REPLAN].reshape(-1).tolist()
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--gates", nargs="+", default=None, help="gate specs (default: the Cartpole sweep)")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default="runs/exp1")
    p.add_argument("--planner", default=None,
                   help="planner sizes replacing the checkpoint preset's, e.g. population=400,iterations=5")
    args = p.parse_args(argv)
    planner_cfg = parse_planner(args.planner)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = args.gates or CARTPOLE_SWEEP
    for s in specs:
        make_gate(s)  # fail early on a bad spec
    w = _load(args.checkpoint)
    fsa_path = out / "fsa_calibration.pt"
    if any(parse_gate_spec(s)[0] == "fsa" for s in specs) and not fsa_path.exists():
        calibrate_fsa(args.checkpoint, out)
    log = out / "episodes.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    mixed = {json.dumps(r.get("planner", {}), sort_keys=True) for r in records} - {json.dumps(planner_cfg, sort_keys=True)}
    if mixed:
        raise SystemExit(f"{log} holds episodes of another planner config ({', '.join(sorted(mixed))}); "
                         f"use another --out for --planner {args.planner or '(preset)'}")
    done = {(r["spec"], r["seed"]) for r in records}
    todo = [(args.checkpoint, s, seed, str(fsa_path), planner_cfg) for s in specs for seed in range(args.seeds)
            if (s, seed) not in done]
    with open(log, "a") as f, tqdm(total=len(todo), desc="exp1 episodes") as bar:
        if args.workers > 1:
            pool = mp.get_context("spawn").Pool(args.workers)
            results = pool.imap_unordered(_star, todo)
        else:
            pool, results = None, map(_star, todo)
        for rec in results:
            records.append(rec)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            bar.set_postfix_str(f"{rec['label']} seed {rec['seed']}: {rec['reward']:.1f}, {rec['replans']} replans")
            bar.update()
        if pool is not None:
            pool.close()
            pool.join()
    rows = write_tables(records, specs, out, PAPER_CP if w["task"].name == "pets_cartpole" else {})
    plot(records, rows, out, w["preset"].plan_horizon, f"Experiment I, {w['task'].name}")
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main()
