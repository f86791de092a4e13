"""The EA's host work per generation: `make_offspring` (selection, crossover with pruning and
trimming, mutation, the validity checks) on populations of small, grown and max-size bodies,
and `layout` / `rest_overlaps` of one body.

A stream plans every B=1 run's generation on the critical path of every step (issue 19), and
bodies grow over a run, so the cost is measured at the sizes a run goes through: the initial
population (5-10 modules), after 10 and 60 generations of selection for size (a run's bodies
pushed towards the 30-module bound), and random max-size bodies.  Default population 50,
offspring 10 (SPEC 5).  Medians of ``--repeats`` generations from the same population.

    python bench/bench_plan.py --out bench/plan-cpu.json
    PYTHONPATH=/path/to/an/older/checkout python bench/bench_plan.py --out /tmp/plan-old.json   # the same on older code
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import write_json  # noqa: E402


def grown_population(generations: int, seed: int):
    """A population after ``generations`` of selection for size (random bodies at 0)."""
    from mjxevo import config as C
    from mjxevo.evolve import initial_population, make_offspring, select_survivors

    body_cfg, evolve_cfg = C.BodyConfig(), C.EvolveConfig()
    rng = np.random.default_rng(seed)
    pop = initial_population(rng, evolve_cfg.population, body_cfg, 1)
    fitness = rng.random(len(pop))
    for _ in range(generations):
        everyone = pop + [o.body for o in make_offspring(rng, pop, fitness, body_cfg, evolve_cfg)]
        f = np.array([b.n_modules + rng.random() for b in everyone])
        chosen = select_survivors(rng, f, len(pop), evolve_cfg.survivor_tournament)
        pop, fitness = [everyone[i] for i in chosen], f[chosen]
    return pop, fitness


def max_size_population(seed: int):
    from mjxevo import config as C
    from mjxevo.body.genotype import random_body

    body_cfg, evolve_cfg = C.BodyConfig(), C.EvolveConfig()
    rng = np.random.default_rng(seed)
    return [random_body(rng, body_cfg.max_modules, 1, body_cfg.brick_probability, geometry=body_cfg.geometry)
            for _ in range(evolve_cfg.population)], rng.random(evolve_cfg.population)


def offspring_ms(pop, fitness, repeats: int) -> float:
    from mjxevo import config as C
    from mjxevo.evolve import make_offspring

    body_cfg, evolve_cfg = C.BodyConfig(), C.EvolveConfig()
    rng = np.random.default_rng(1)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        make_offspring(rng, pop, fitness, body_cfg, evolve_cfg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def layout_ms(pop, repeats: int) -> tuple[float, float]:
    from mjxevo import config as C
    from mjxevo.body.layout import layout, rest_overlaps

    geometry = C.BodyConfig().geometry
    lays = [layout(b, geometry) for b in pop]
    best_layout = best_overlaps = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for b in pop:
            layout(b, geometry)
        t1 = time.perf_counter()
        for lay in lays:
            rest_overlaps(lay)
        t2 = time.perf_counter()
        best_layout, best_overlaps = min(best_layout, (t1 - t0) / len(pop)), min(best_overlaps, (t2 - t1) / len(pop))
    return best_layout * 1e3, best_overlaps * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=30, help="generations timed per population (median; default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "plan.json")
    a = p.parse_args(argv)
    import mjxevo

    rows = []
    out = {"machine": platform.node(), "cpu_count": os.cpu_count(), "python": platform.python_version(), "argv": sys.argv[1:],
           "date": time.strftime("%Y-%m-%d %H:%M"), "package": str(Path(mjxevo.__file__).resolve().parent), "rows": rows}
    print("| population | mean modules | make_offspring ms per generation of 10 | layout ms per body | rest_overlaps ms per body |\n|---|---|---|---|---|")
    cases = [(f"after {g} generations of selection for size", lambda g=g: grown_population(g, a.seed)) for g in (0, 10, 60)]
    cases.append(("random max-size bodies", lambda: max_size_population(a.seed + 11)))
    for name, make in cases:
        pop, fitness = make()
        row = {"population": name, "mean_modules": float(np.mean([b.n_modules for b in pop])),
               "make_offspring_ms": offspring_ms(pop, fitness, a.repeats)}
        row["layout_ms"], row["rest_overlaps_ms"] = layout_ms(pop, 5)
        rows.append(row)
        print(f"| {name} | {row['mean_modules']:.1f} | {row['make_offspring_ms']:.2f} | {row['layout_ms']:.3f} | {row['rest_overlaps_ms']:.3f} |", flush=True)
        write_json(a.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
