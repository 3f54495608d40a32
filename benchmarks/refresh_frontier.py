"""A first probe of graded replanning (issue #29): reward against planning FLOPs, iCEM + N-Skip against refreshes.

    python benchmarks/refresh_frontier.py --checkpoint runs/exp1_model/h200_seed1/checkpoint_ep25.pt \\
        --reference docs/results/budget_offline_seed1/episodes.jsonl --out runs/refresh_frontier

Every setting of :data:`SETTINGS` runs one Experiment I episode per seed
(:func:`torchrl_aui.experiments.run_episode`, env seed 10000 + seed) with
the iCEM planner of :data:`ICEM` (the ``icem_large`` sizes); a graded
setting adds a :class:`~torchrl_aui.gated.Refresh` with the cheap iCEM of
:data:`CHEAP`. An episode's compute is its planning FLOPs (full plans,
refreshes and the gate), reported as a fraction of PETS-CEM's, read from
``--reference`` (episodes of the ``baseline`` spec on the same model and
seeds, e.g. the 200-candidate CEM of the offline budget comparison). Each
graded setting is compared with iCEM + N-Skip at the same FLOPs, paired by
seed: N-Skip's reward on a seed is interpolated linearly between the two
N-Skip settings around the graded setting's mean FLOPs (Student's t
interval over the seeds). A refresh that a gate other than N-Skip triggers
is also compared, the same way, with the refresh schedules (one plan, then
a refresh every k steps, of any population, with as many particles) at its
FLOPs: does the gate pick the steps better than a clock? The log
(``episodes.jsonl``) resumes; writes ``table.csv``, ``table.md`` and the
figure ``frontier.png``. A ``--reference`` that lacks seeds or does not
exist yet (PETS-CEM still running beside it) only defers the report: the
episodes run and are logged, and the same command reports once it has
them.
"""
from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

from torchrl_aui.analysis import paired_vs_nskip
from torchrl_aui.experiments import SweepRunner, run_episode
from torchrl_aui.io import read_jsonl
from torchrl_aui.viz.tables import markdown_table

ICEM = {"planner": "icem", "population": 100, "elites": 10, "iterations": 3, "particles": 10}
"""The full planner: iCEM, 100 candidates decaying by 1.25 over 3 iterations, 10 elites, 10 particles."""

CHEAP = {"population": 16, "elites": 4, "iterations": 1, "keep_elites": 0.75}
"""The refresh planner: the same iCEM with 16 candidates and one iteration, keeping the full plan's 3 elites
(20 of the full plan's 254 evaluations)."""

NSKIP = (0, 1, 2, 3, 5, 7, 9, 14, 19, 29)
"""The iCEM + N-Skip curve (n = 0 is PETS with iCEM)."""

SETTINGS = {
    **{f"nskip{n}": ("nskip:n=%d" % n, None) for n in NSKIP},
    "fsa 0.9647": ("fsa:c=0.9647", None),
    "spread 0.1": ("spread:tau=0.1", None),
    "refresh every step": ("nskip:n=24", "nskip:n=0"),
    "refresh every 2nd step": ("nskip:n=24", "nskip:n=1"),
    "refresh every 4th step": ("nskip:n=24", "nskip:n=3"),
    "spread 0.1 + refresh every step": ("spread:tau=0.1", "nskip:n=0"),
    "spread 0.1 + refresh every 2nd step": ("spread:tau=0.1", "nskip:n=1"),
    "refresh(36) every step": ("nskip:n=24", "nskip:n=0", {**CHEAP, "population": 36}),
    "refresh(76) every step": ("nskip:n=24", "nskip:n=0", {**CHEAP, "population": 76}),
    "fsa 0.8 refresh(36)": ("nskip:n=24", "fsa:c=0.8", {**CHEAP, "population": 36}),
    "fsa 0.7 refresh(36)": ("nskip:n=24", "fsa:c=0.7", {**CHEAP, "population": 36}),
    "fsa 0.9 refresh(56)": ("nskip:n=24", "fsa:c=0.9", {**CHEAP, "population": 56}),
    "fsa 0.85 refresh(56)": ("nskip:n=24", "fsa:c=0.85", {**CHEAP, "population": 56}),
    "fsa 0.5 refresh(56)": ("nskip:n=24", "fsa:c=0.5", {**CHEAP, "population": 56}),
    "fsa 0.5 refresh(116)": ("nskip:n=24", "fsa:c=0.5", {**CHEAP, "population": 116}),
    "refresh(30, 5 particles) every step": ("nskip:n=24", "nskip:n=0", {**CHEAP, "population": 30, "particles": 5}),
    "refresh(24, 5 particles) every step": ("nskip:n=24", "nskip:n=0", {**CHEAP, "population": 24, "particles": 5}),
    "refresh(66, 5 particles) every step": ("nskip:n=24", "nskip:n=0", {**CHEAP, "population": 66, "particles": 5}),
    "refresh(146, 5 particles) every step": ("nskip:n=24", "nskip:n=0",
                                             {**CHEAP, "population": 146, "particles": 5}),
}
"""``setting: (gate spec, refresh gate spec or None[, refresh planner])``, the refresh planner :data:`CHEAP`
unless given. N-Skip(24) keeps a plan until it is used up; with a refresh every k steps a plan never gets that old,
so its settings plan fully once (and N-Skip(n) under a refresh at every step never replans fully either: a refresh
restarts the plan's age).

They were fixed in steps, each before its episodes ran on the seed-1 model:

1. the N-Skip curve and the first five refresh settings, before any episode;
2. the 36- and 76-candidate refreshes (for 4 and 8 % of PETS-CEM's FLOPs), after step 1 had been seen;
3. the six ``fsa`` settings, a larger refresh where FSA (at percentile ``c`` of the checkpoint's step-0 errors)
   distrusts the kept plan, chosen from a pilot on another model (episodes 100-104 of an iCEM-trained Cartpole
   model), four for about 2 % and two for about 4 and 8 %; with them the rule that picks the 2 % point: the highest
   mean reward on seeds 0-9 among the settings at <= 2 % of PETS-CEM's FLOPs;
4. the 30- and 24-candidate refreshes with 5 particles (about 1.9 and 1.5 %), after steps 1-3 had been seen on
   seeds 0-9 of the Zen 3 model (none at >= 98 % there at <= 2 %), from the same pilot; the rule then picked the
   30-candidate one, and the held-out seeds 10-19 confirm or not;
5. the same method at about 4 and 8 % (66 and 146 candidates), after that pick;
6. ``fsa 0.9647`` and ``spread 0.1``, iCEM with the Experiment I thresholds and full replans only (the best gates
   on the frontier), last."""


def jobs(checkpoint: str, seeds) -> list[dict]:
    out = []
    for setting, (spec, refresh, *cheap) in SETTINGS.items():
        for seed in seeds:
            job = {"setting": setting, "checkpoint": checkpoint, "spec": spec, "seed": seed, "planner": ICEM}
            if refresh is not None:
                job["refresh"] = {"gate": refresh, **(cheap[0] if cheap else CHEAP)}
            out.append(job)
    return out


def flops(record: dict) -> float:
    """Planning FLOPs of an episode: full plans, refreshes and the gate."""
    return record["plan_flops"] + record.get("refresh_flops", 0) + record["gate_flops"]


def plan_time(record: dict) -> float:
    """Planning seconds of an episode: full plans and refreshes."""
    return record["plan_time"] + record.get("refresh_time", 0.0)


def scheduled(setting: str) -> bool:
    """One plan, then a refresh every k steps (of any size): the schedule that a gated refresh must beat."""
    spec, refresh, *_ = SETTINGS[setting]
    return spec == "nskip:n=24" and refresh is not None and refresh.startswith("nskip:")


def particles(setting: str) -> int | None:
    """The refresh planner's particles, ``None`` where it keeps the full planner's."""
    cheap = SETTINGS[setting][2:]
    return {**CHEAP, **(cheap[0] if cheap else {})}.get("particles")


def gated(setting: str) -> bool:
    """A refresh where a gate other than N-Skip distrusts the kept plan."""
    refresh = SETTINGS[setting][1]
    return refresh is not None and not refresh.startswith("nskip:")


def report(records: list[dict], reference: list[dict]) -> list[dict]:
    """One row per setting: reward, FLOPs against PETS-CEM's, graded settings against N-Skip at equal FLOPs, and
    gated refreshes against the refresh schedules (:func:`scheduled`, with as many particles) at equal FLOPs, all
    paired by seed."""
    pets_cem = sum(flops(r) for r in reference) / len(reference)
    pets_cem_reward = sum(r["reward"] for r in reference) / len(reference)
    per_plan = sum(flops(r) for r in records if r["setting"] == "nskip0") / sum(
        r["steps"] for r in records if r["setting"] == "nskip0")

    def as_rate(r):  # the FLOPs of an episode in full iCEM plans per step: N-Skip's rate on one scale
        return {**r, "replans": flops(r) / per_plan}

    curve = [as_rate(r) for r in records if r["setting"].startswith("nskip")]
    rows = []
    for setting in SETTINGS:
        eps = [r for r in records if r["setting"] == setting]
        if not eps:
            continue
        rewards = [r["reward"] for r in eps]
        mean = sum(rewards) / len(rewards)
        std = math.sqrt(sum((w - mean) ** 2 for w in rewards) / len(rewards))
        row = {"setting": setting, "seeds": len(eps), "reward_mean": mean, "reward_std": std,
               "reward_vs_pets_cem": mean / pets_cem_reward,
               "flops_vs_pets_cem": sum(flops(r) for r in eps) / len(eps) / pets_cem,
               "replan_rate": sum(r["replans"] for r in eps) / sum(r["steps"] for r in eps),
               "refresh_rate": sum(r.get("refreshes", 0) for r in eps) / sum(r["steps"] for r in eps),
               "plan_time": sum(plan_time(r) for r in eps) / len(eps)}
        if not setting.startswith("nskip"):
            cmp = paired_vs_nskip([as_rate(r) for r in eps], curve)
            row.update({k: cmp[k] for k in ("nskip_reward_mean", "diff_mean", "diff_ci_low", "diff_ci_high")})
            row["wins"] = f"{sum(d > 0 for d in cmp['diffs'])}/{len(cmp['diffs'])}"
        schedule = [as_rate(r) for r in records if scheduled(r["setting"])
                    and particles(r["setting"]) == particles(setting)] if gated(setting) else []
        if schedule:
            cmp = paired_vs_nskip([as_rate(r) for r in eps], schedule)
            row.update({"schedule_reward_mean": cmp["nskip_reward_mean"], "vs_schedule_mean": cmp["diff_mean"],
                        "vs_schedule_ci_low": cmp["diff_ci_low"], "vs_schedule_ci_high": cmp["diff_ci_high"]})
        rows.append(row)
    return rows


def frontier_rows(rows: list[dict], records: list[dict], task: str) -> list[dict]:
    """``rows`` as rows of ``compute_frontier.csv`` (its ``COLUMNS``), the refresh setting spelt out."""
    out = []
    for row in rows:
        spec, refresh, *cheap = SETTINGS[row["setting"]]
        eps = [r for r in records if r["setting"] == row["setting"]]
        per_episode = sum(flops(r) for r in eps) / len(eps)
        text = "none" if refresh is None else " ".join(
            [refresh, *(f"{k}={v}" for k, v in (cheap[0] if cheap else CHEAP).items())])
        out.append({"task": task, "planner": "icem", "gate": spec, "seeds": row["seeds"],
                    "reward_mean": row["reward_mean"], "reward_std": row["reward_std"],
                    "flops_per_episode": per_episode, "flops_ratio_vs_pets_cem": row["flops_vs_pets_cem"],
                    "replan_rate": row["replan_rate"], "refresh": text})
    return out


def family(setting: str) -> str:
    """The legend entry of a setting in :func:`plot`."""
    spec, refresh, *_ = SETTINGS[setting]
    if refresh is None:
        return "iCEM + N-Skip" if spec.startswith("nskip") else "iCEM + a gate"
    if gated(setting):
        return f"a refresh where {refresh.split(':')[0].upper()} distrusts the plan"
    if not spec.startswith("nskip"):
        return f"{spec.split(':')[0].capitalize()} replans, refreshes between"
    return "one plan, then a refresh every k steps" + (f" ({particles(setting)} particles)" if particles(setting) else "")


def plot(rows: list[dict], path: str | Path, title: str = "") -> Path:
    """Reward (mean ± std) against planning FLOPs as a share of PETS-CEM's, log x, one marker per :func:`family`."""
    import matplotlib.ticker

    from torchrl_aui.viz.style import new_figure, save_figure

    fig = new_figure((8, 5))
    ax = fig.subplots()
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(family(row["setting"]), []).append(row)
    for (name, rs), marker in zip(groups.items(), "osD^v<>"):
        rs = sorted(rs, key=lambda r: r["flops_vs_pets_cem"])
        ax.errorbar([100 * r["flops_vs_pets_cem"] for r in rs], [r["reward_mean"] for r in rs],
                    yerr=[r["reward_std"] for r in rs], fmt=marker + ("-" if name == "iCEM + N-Skip" else ""),
                    capsize=3, ms=5, lw=1, label=name)
    pets_cem = rows[0]["reward_mean"] / rows[0]["reward_vs_pets_cem"]
    ax.plot([100], [pets_cem], "k*", ms=10, label="PETS-CEM")
    ax.axhline(0.98 * pets_cem, color="grey", ls="--", lw=1, label="98 % of PETS-CEM")
    ax.axvline(2, color="grey", ls=":", lw=1, label="2 % of its FLOPs")
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g} %"))
    ax.set_ylim(max(min(r["reward_mean"] - r["reward_std"] for r in rows), 0.5 * pets_cem), None)
    ax.set_xlabel("planning FLOPs per episode, of PETS-CEM's (full plans, refreshes and gate)")
    ax.set_ylabel(f"reward ({rows[0]['seeds']} seeds, mean ± std)")
    ax.set_title(title or "Graded replanning: reward against planning FLOPs")
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def markdown(rows: list[dict]) -> str:
    def fmt(r):
        diff = (f"{r['diff_mean']:+.1f} [{r['diff_ci_low']:+.1f}, {r['diff_ci_high']:+.1f}]"
                if "diff_mean" in r and not math.isnan(r["diff_mean"]) else "")
        return [r["setting"], r["seeds"], f"{r['reward_mean']:.1f} ± {r['reward_std']:.1f}",
                f"{100 * r['reward_vs_pets_cem']:.1f} %", f"{100 * r['flops_vs_pets_cem']:.2f} %",
                f"{r['replan_rate']:.3f}", f"{r['refresh_rate']:.3f}", f"{r['plan_time']:.1f}",
                f"{r['nskip_reward_mean']:.1f}" if "nskip_reward_mean" in r else "", diff, r.get("wins", ""),
                f"{r['schedule_reward_mean']:.1f}" if "schedule_reward_mean" in r else "", vs_schedule(r)]

    def vs_schedule(r):
        if "vs_schedule_mean" not in r or math.isnan(r["vs_schedule_mean"]):
            return ""
        return f"{r['vs_schedule_mean']:+.1f} [{r['vs_schedule_ci_low']:+.1f}, {r['vs_schedule_ci_high']:+.1f}]"

    return markdown_table(["setting", "seeds", "reward", "of PETS-CEM", "FLOPs of PETS-CEM", "full replans",
                           "refreshes", "plan time [s]", "iCEM + N-Skip at those FLOPs",
                           "difference [95 % CI]", "seeds won", "refresh schedule at those FLOPs",
                           "difference [95 % CI]"], [fmt(r) for r in rows])


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--reference", required=True, help="episodes.jsonl holding PETS-CEM ('baseline') episodes")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), metavar="SEED")
    p.add_argument("--out", default="runs/refresh_frontier")
    p.add_argument("--csv", default=None, help="also write the rows into this compute_frontier.csv (its rows of "
                   "--task replaced, the others kept)")
    p.add_argument("--task", default="cartpole_seed1", help="the task name of the rows in --csv and the figure")
    p.add_argument("--figure", default=None, help="reward against FLOPs (default: <out>/frontier.png)")
    SweepRunner.add_arguments(p)
    return p


def _baseline(path: str, seeds) -> list[dict]:
    """PETS-CEM's (``baseline``) episodes of ``seeds`` in ``path``, none if it does not exist."""
    if not Path(path).exists():
        return []
    return [r for r in read_jsonl(path, what="reference episodes") if r.get("spec") == "baseline" and r["seed"] in seeds]


def _missing(reference: list[dict], seeds) -> list[int]:
    return sorted(set(seeds) - {r["seed"] for r in reference})


def load_reference(path: str, seeds) -> list[dict]:
    """PETS-CEM's (``baseline``) episodes of ``seeds`` in ``path``; exits if one is missing."""
    reference = _baseline(path, seeds)
    missing = _missing(reference, seeds)
    if missing:
        raise SystemExit(f"{path} lacks PETS ('baseline') episodes of seeds {missing}; the episodes are logged, "
                         f"rerun once it has them to report")
    return reference


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    seeds = list(args.seeds)
    missing = _missing(_baseline(args.reference, seeds), seeds)
    if missing:
        print(f"{args.reference} lacks PETS-CEM's episodes of seeds {missing}: running the episodes, "
              f"reporting once it has them")
    runner = SweepRunner.from_args(args)
    todo = jobs(args.checkpoint, seeds)
    records = runner.run(run_episode, todo, out / "episodes.jsonl", key=("setting", "seed"), desc="episodes")
    reference = load_reference(args.reference, seeds)
    records = [{**r, "setting": job["setting"]} for job, r in zip(todo, records)]  # the runner keeps job order
    rows = report(records, reference)
    with open(out / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    if args.csv:
        from compute_frontier import write_rows  # benchmarks/compute_frontier.py: a script beside this one

        write_rows(args.csv, frontier_rows(rows, records, args.task))
    table = markdown(rows)
    (out / "table.md").write_text(table)
    plot(rows, args.figure or out / "frontier.png", title=f"Graded replanning, {args.task}, seeds {seeds[0]}-{seeds[-1]}")
    print(table, end="")
    return rows


if __name__ == "__main__":
    main()
