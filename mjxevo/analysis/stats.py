"""The study's numbers: curves (mean ± std over repetitions), the fitness at a fixed
number of function evaluations, rank tests between budgets, best bodies.

Pure functions over `RunData` (numpy arrays of the ``generations`` table)."""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy import stats as sps

from mjxevo.analysis.data import RunData, best_individual

PAPER_EVALUATIONS = 100_000


def group_runs(runs: list[RunData], key) -> dict:
    out: dict = {}
    for r in runs:
        out.setdefault(key(r), []).append(r)
    return dict(sorted(out.items()))


def mean_std_curve(runs: list[RunData], column: str = "mean_fitness") -> dict:
    """Per generation index: x values (bodies, evaluations), mean and std (ddof=1; 0 for one run)
    of ``column`` over the runs that reached that generation, and how many did (n)."""
    length = max((r.done_generations for r in runs), default=0)
    out = {k: [] for k in ("generation", "bodies", "evaluations", "mean", "std", "n")}
    for g in range(length):
        have = [r for r in runs if r.done_generations > g]
        vals = np.array([r.gens[column][g] for r in have], dtype=float)
        out["generation"].append(g)
        out["bodies"].append(float(np.mean([r.gens["bodies"][g] for r in have])))
        out["evaluations"].append(float(np.mean([r.gens["evaluations"][g] for r in have])))
        out["mean"].append(float(vals.mean()))
        out["std"].append(float(vals.std(ddof=1)) if len(vals) > 1 else 0.0)
        out["n"].append(len(vals))
    return out


def curves_by_budget(runs: list[RunData]) -> dict:
    """{env: {budget: curve}} pooling controller counts and repetitions (the paper's figure 2)."""
    out: dict = {}
    for (env, budget), rs in group_runs(runs, lambda r: (r.env, r.budget)).items():
        out.setdefault(env, {})[budget] = mean_std_curve(rs)
    return out


def curves_by_experiment(runs: list[RunData]) -> dict:
    """{env: {(budget, controllers): curve}} over repetitions."""
    out: dict = {}
    for (env, budget, c), rs in group_runs(runs, lambda r: r.experiment).items():
        out.setdefault(env, {})[(budget, c)] = mean_std_curve(rs)
    return out


def generation_at_evaluations(run: RunData, evaluations: float) -> int | None:
    """Index of the first generation whose cumulative evaluations reach ``evaluations``."""
    ev = run.gens["evaluations"]
    idx = np.nonzero(ev >= evaluations)[0]
    return int(idx[0]) if len(idx) else None


def fitness_at_evaluations(runs: list[RunData], target: float = PAPER_EVALUATIONS) -> dict:
    """Each run's population mean fitness at the first generation with >= target evaluations.

    When some run has not reached ``target`` (a partial or smaller study), the point used is
    the largest number of evaluations every run has reached (the smallest final count), and
    ``effective`` / ``note`` say so."""
    runs = [r for r in runs if r.done_generations > 0]
    if not runs:
        return {"target": target, "effective": None, "note": "no run has a finished generation", "values": {}}
    reach = min(float(r.gens["evaluations"][-1]) for r in runs)
    effective = float(target) if reach >= target else reach
    if effective == target:
        note = f"every run reached {target:,.0f} evaluations: each run's first generation with >= {target:,.0f}"
    else:
        short = [r.name for r in runs if r.gens["evaluations"][-1] < target]
        note = (f"{len(short)} of {len(runs)} runs have fewer than {target:,.0f} evaluations; used instead the first generation "
                f"with >= {effective:,.0f} evaluations (the smallest final count over all runs)")
    values: dict = {}
    for r in runs:
        g = generation_at_evaluations(r, effective)
        values.setdefault(r.env, {}).setdefault(r.budget, []).append({
            "run": r.name, "controllers": r.controllers, "seed": r.seed, "generation": g,
            "evaluations": int(r.gens["evaluations"][g]), "mean_fitness": float(r.gens["mean_fitness"][g]),
        })
    values = {e: dict(sorted(v.items())) for e, v in sorted(values.items())}
    return {"target": float(target), "effective": effective, "note": note, "values": values}


def mannwhitney_p(xa, xb) -> float:
    """Two-sided Mann-Whitney U p-value (the report's rank test)."""
    return float(sps.mannwhitneyu(np.asarray(xa, float), np.asarray(xb, float), alternative="two-sided").pvalue)


def smallest_p(n_a: int, n_b: int) -> float:
    """The smallest two-sided p `mannwhitney_p` can give for samples of n_a and n_b (complete
    separation, no ties; the same method scipy picks for real samples of those sizes)."""
    if n_a < 1 or n_b < 1:
        return float("nan")
    return mannwhitney_p(np.arange(n_a), np.arange(n_a, n_a + n_b))


def rank_tests(at_evals: dict) -> list[dict]:
    """Two-sided Mann-Whitney U and Wilcoxon rank-sum tests between every pair of budgets per
    terrain, with the smallest Mann-Whitney p their n can reach (`smallest_p`)."""
    out = []
    for env, by_budget in at_evals["values"].items():
        for a, b in combinations(sorted(by_budget), 2):
            xa = np.array([v["mean_fitness"] for v in by_budget[a]])
            xb = np.array([v["mean_fitness"] for v in by_budget[b]])
            row = {"env": env, "budget_a": a, "budget_b": b, "n_a": len(xa), "n_b": len(xb),
                   "median_a": float(np.median(xa)), "median_b": float(np.median(xb)),
                   "mannwhitney_u": None, "mannwhitney_p": None, "ranksums_z": None, "ranksums_p": None,
                   "smallest_p": smallest_p(len(xa), len(xb))}
            if len(xa) and len(xb):
                mw = sps.mannwhitneyu(xa, xb, alternative="two-sided")
                rs = sps.ranksums(xa, xb)
                row.update(mannwhitney_u=float(mw.statistic), mannwhitney_p=float(mw.pvalue),
                           ranksums_z=float(rs.statistic), ranksums_p=float(rs.pvalue))
            out.append(row)
    return out


def best_per_experiment(runs: list[RunData]) -> list[dict]:
    """Fittest body ever evaluated per (env, budget, controllers), with its run and generation."""
    out = []
    for (env, budget, c), rs in group_runs(runs, lambda r: r.experiment).items():
        best = None
        for r in rs:
            b = best_individual(r)
            if b is not None and (best is None or b["fitness"] > best["fitness"]):
                best = {**b, "run": r.name}
        if best is not None:
            out.append({"env": env, "budget": budget, "controllers": c, **best})
    return out


def terrain_description(terrain: dict) -> str:
    """A run's ground in words, e.g. 'hills 0.35 m high every 2 m (triangle, base 0.8 m), first crest 1.1 m ahead and behind'."""
    if terrain["name"] == "flat" or terrain["hill_height"] == 0:
        return "flat"
    return (f"{terrain['name']} {terrain['hill_height']:g} m high every {terrain['hill_period']:g} m "
            f"({terrain['hill_profile']}, base {terrain['hill_base']:g} m), first crest {terrain['first_ridge']:g} m ahead and behind")


def experiment_settings(runs: list[RunData]) -> list[dict]:
    """What each experiment (terrain, budget, controllers) was run with: its ground, physics
    preset, evaluation duration, EA sizes and learner; one row per distinct combination."""
    rows: dict = {}
    for r in runs:
        c = r.config
        key = (r.env, r.budget, r.controllers, terrain_description(c["terrain"]), c["physics"], float(c["control"]["duration"]),
               int(c["evolve"]["population"]), int(c["evolve"]["offspring"]), int(c["generations"]), c["learn"]["learner"])
        rows.setdefault(key, []).append(r.name)
    names = ("env", "budget", "controllers", "terrain", "physics", "duration", "population", "offspring", "generations", "learner")
    return [{**dict(zip(names, k)), "runs": len(v)} for k, v in sorted(rows.items())]


def run_summary(r: RunData) -> dict:
    s = {"run": r.name, "env": r.env, "budget": r.budget, "controllers": r.controllers, "seed": r.seed,
         "generations_done": r.done_generations, "generations_expected": r.expected_generations + 1, "complete": r.complete}
    if r.done_generations:
        s["final"] = {c: (int(r.gens[c][-1]) if c in ("generation", "evaluations", "bodies") else float(r.gens[c][-1]))
                      for c in ("generation", "evaluations", "bodies", "mean_fitness", "best_fitness", "median_fitness")}
    return s
