"""What re-scoring whole populations under reference (mjxevo.rescore, issue 36) costs, as CPU
seconds per run of paper.toml (and per study: paper.toml, paper10.toml).

A run re-scores, at its end, the population of its claims generation (the first with 100,000
function evaluations: figure 3's) and of its last generation: 50 members each in paper.toml, one
reference evaluation per member.  B=1 runs reach 100,000 evaluations at their last generation
(one population); B=30 and B=50 runs at generation 329 and 195 (two).

The sample: --per-env bodies of a run of bench/evolved-fidelity.json (issue 14: evolved under
`euler`, "f5-euler" there, budget 20, 5 generations; 40 bodies a run, 30-s evaluations), spread
over the run's fitness ranks (every k-th by stored fitness: a population is not only its
elites), per terrain.  Each is simulated by `mjxevo.rescore.reference_job` (what a run's
re-score simulates) and, for the share of a run's own cost, under its own preset, on a
one-process pool; the CPU seconds are measured in the process that ran them.

    python bench/bench_rescore_cost.py --out bench/rescore-cost-cpu.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo import audit, rescore  # noqa: E402
from mjxevo import config as C  # noqa: E402
from mjxevo.run import RunConfig  # noqa: E402
from mjxevo.sim.backends.cpu import CpuPool  # noqa: E402
from harness import Table, add_evolved_source_args, evolved_runs, write_json  # noqa: E402  (bench/ on the path)

# paper.toml (SPEC 7): population 50, offspring 10; B=1 9995 generations, B=30/B=50 495.
POPULATION = 50
RUNS = {"paper": {1: 30, 30: 30, 50: 30}, "paper10": {1: 60, 30: 60, 50: 60}}  # runs per budget (2 terrains x 3 controller counts x seeds)
GENERATIONS = {1: 9995, 30: 495, 50: 495}


def populations_rescored(budget: int) -> int:
    """Populations a paper.toml run of this budget re-scores (`mjxevo.rescore.targets`)."""
    evaluations = [(g, (POPULATION + 10 * g) * budget) for g in range(GENERATIONS[budget] + 1)]
    return len(rescore.targets(evaluations))


def run_evaluations(budget: int) -> int:
    return (POPULATION + 10 * GENERATIONS[budget]) * budget


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_evolved_source_args(p, ROOT, "rescore-cost-cpu.json")
    p.add_argument("--per-env", type=int, default=10, help="bodies sampled per terrain (default 10 of 40)")
    a = p.parse_args()
    sample = []
    for env, r, physics in evolved_runs(a):
        cand = np.array(r["cand"])
        order = np.argsort(-cand, kind="stable")
        picked = order[np.linspace(0, len(order) - 1, a.per_env).round().astype(int)]
        cfg = dict(RunConfig(terrain=C.TerrainConfig(env)).deterministic_dict(), physics_settings=physics)
        phys = audit.physics_of(cfg)
        pool = CpuPool(phys.control, phys.fitness, phys.body.geometry.joint_range, workers=1)
        members = [rescore.Member(int(i), k, r["genotypes"][i], tuple(r["params"][i]), float(cand[i])) for k, i in enumerate(picked)]
        t0 = time.perf_counter()
        ref_fit, ref_cpu = audit.run_jobs(pool, [rescore.reference_job(phys, m) for m in members])
        own_fit, own_cpu = audit.run_jobs(pool, audit.jobs(phys, [audit.Elite(m.individual_id, m.position, m.genotype, m.params, m.stored)
                                                                  for m in members])["replay"])
        wall = time.perf_counter() - t0
        print(f"{env}: {len(members)} bodies, reference {ref_cpu.mean():.3f} CPU s per evaluation (range {ref_cpu.min():.2f}-{ref_cpu.max():.2f}), "
              f"own {own_cpu.mean():.3f}; kept under reference {ref_fit.mean() / own_fit.mean() * 100:.0f} % of the mean; {wall:.0f} s wall",
              flush=True)
        sample.append({"env": env, "bodies": len(members), "individuals": [int(i) for i in picked],
                       "reference_cpu_s": ref_cpu.tolist(), "own_cpu_s": own_cpu.tolist(), "reference": ref_fit.tolist(), "own": own_fit.tolist()})
    ref_per_eval = float(np.mean([s for x in sample for s in x["reference_cpu_s"]]))
    own_per_eval = float(np.mean([s for x in sample for s in x["own_cpu_s"]]))
    per_budget = {}
    t = Table([("budget", 6, "d"), ("populations", 11, "d"), ("reference evals", 15, "d"), ("CPU s per run", 13, ".0f"),
               ("run's own CPU s (est.)", 22, ",.0f"), ("share %", 8, ".2f")])
    t.print_header()
    for b in (1, 30, 50):
        n = populations_rescored(b) * POPULATION
        own = run_evaluations(b) * own_per_eval
        per_budget[b] = {"populations": populations_rescored(b), "evaluations": n, "cpu_s": n * ref_per_eval, "run_cpu_s": own,
                         "share": n * ref_per_eval / own}
        t.print_row(b, populations_rescored(b), n, n * ref_per_eval, own, 100 * n * ref_per_eval / own)
    studies = {name: {"runs": sum(runs.values()), "cpu_s": sum(per_budget[b]["cpu_s"] * k for b, k in runs.items())} for name, runs in RUNS.items()}
    for name, s in studies.items():
        print(f"{name}.toml: {s['runs']} runs, {s['cpu_s']:,.0f} CPU s = {s['cpu_s'] / 3600:.1f} CPU h "
              f"({s['cpu_s'] / 16 / 60:.0f} min on 16 cores)")
    write_json(a.out, {"bench": "rescore_cost", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv),
                       "machine": f"{platform.node()} {platform.machine()}", "reference_cpu_s_per_evaluation": ref_per_eval,
                       "own_cpu_s_per_evaluation": own_per_eval, "per_budget": per_budget, "studies": studies, "sample": sample})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
