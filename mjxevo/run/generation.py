"""One generation of a run: plan it (new bodies and their learning keys), evaluate it
(every body learns, batched with the other runs'), record it (survivor selection, rows),
and commit it (one database transaction: the run's whole state).

A generation is determined by the run's config and seed: its EA random numbers come from
(seed, generation), each body's learning key from (seed, generation, index).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body
from mjxevo.evolve import initial_population, make_offspring, select_survivors
from mjxevo import killpoints
from mjxevo.run.state import Member, RunState


def generation_rng(seed: int, generation: int) -> np.random.Generator:
    return np.random.default_rng([seed, generation, 0x45A])


def evaluations_per_body(learn: C.LearnConfig) -> int:
    return 1 if learn.learner == "evosearch" else learn.budget


@functools.lru_cache(maxsize=None)
def learning_steps(learn: C.LearnConfig) -> int:
    """Sequential steps of a generation's learning (`lifetime.learning_steps`: the LHS rows
    in one step; B=30 28, B=50 46).  Cached: a stream asks for every run at every commit."""
    from mjxevo.lifetime import learning_steps as steps  # JAX (via mjxevo.lifetime, ~2 s): loaded late on purpose, so that --help, MuJoCo C's workers and a resume check never import it

    return steps(learn)


@dataclass
class GenerationPlan:
    """A run's next generation before learning: its new bodies and where they came from."""

    generation: int
    rng: np.random.Generator  # the generation's EA stream; survivor selection draws from it next
    bodies: list[Body]
    meta: list[tuple]  # per body: (parent1 id, parent2 id, mutation, bound_hit)
    keys: np.ndarray  # per body learning key, [n, 2]


def plan_generation(run: RunState) -> GenerationPlan:
    """The initial population (generation 0) or the offspring of the current population."""
    from mjxevo.lifetime import body_keys  # JAX (via mjxevo.lifetime): loaded late on purpose, see learning_steps

    cfg, generation = run.cfg, run.next_generation
    rng = generation_rng(cfg.seed, generation)
    if generation == 0:
        bodies = initial_population(rng, cfg.evolve.population, cfg.body, cfg.control.n_controllers)
        meta = [(None, None, "initial", False)] * len(bodies)
    else:
        fitness = np.array([m.fitness for m in run.population])
        offspring = make_offspring(
            rng, [m.body for m in run.population], fitness, cfg.body, cfg.evolve,
            mutate_genes=cfg.learn.learner == "evosearch",
        )
        meta = [(run.population[o.parents[0]].id, run.population[o.parents[1]].id, o.mutation, o.bound_hit) for o in offspring]
        bodies = [o.body for o in offspring]
    return GenerationPlan(generation, rng, bodies, meta, body_keys(cfg.seed, generation, len(bodies)))


def evaluate_group(backend, runs: list[RunState], plans: list[GenerationPlan], on_evaluated=None) -> list[list]:
    """Learn every new body of every run in one batched pass; outcomes per run."""
    from mjxevo.lifetime import learn_bodies  # JAX (via mjxevo.lifetime): loaded late on purpose, see learning_steps

    bodies = [b for plan in plans for b in plan.bodies]
    keys = np.concatenate([plan.keys for plan in plans])
    context = [m.body for run in runs for m in run.population]
    outcomes = learn_bodies(backend, bodies, keys, runs[0].cfg.learn, context, on_evaluated=on_evaluated)
    out, start = [], 0
    for plan in plans:
        out.append(outcomes[start : start + len(plan.bodies)])
        start += len(plan.bodies)
    return out


@dataclass
class GenerationRecord:
    """A learned generation as the database stores it (`RunDatabase.commit_generation`)."""

    generation: int
    rows: list[dict]
    population_ids: list[int]
    stats: dict


def record_generation(run: RunState, plan: GenerationPlan, outcomes: list, backend_name: str | list[str]) -> GenerationRecord:
    """Select survivors and advance the run in memory; returns what to write.  ``backend_name``:
    the simulator of every body, or one per body (`row_backends`: a hybrid's placement)."""
    from mjxevo.lifetime import write_back  # JAX (via mjxevo.lifetime): loaded late on purpose, see learning_steps

    cfg, generation = run.cfg, plan.generation
    new_members, rows = [], []
    names = [backend_name] * len(plan.bodies) if isinstance(backend_name, str) else backend_name
    for body, (p1, p2, mutation, bound_hit), o, simulator in zip(plan.bodies, plan.meta, outcomes, names):
        stored_body = write_back(body, o.params) if cfg.learn.lamarckian else body
        member = Member(run.next_id, stored_body, o.fitness, tuple(float(v) for v in o.params))
        run.next_id += 1
        new_members.append(member)
        rows.append({
            "id": member.id, "generation": generation, "parent1": p1, "parent2": p2, "mutation": mutation,
            "genotype": stored_body.to_json(), "n_modules": body.n_modules, "n_hinges": body.n_hinges,
            "learn_dim": int(len(o.params)), "fitness": o.fitness, "n_evaluations": int(len(o.samples_y)),
            "learned_params": [float(v) for v in o.params], "nonfinite": o.nonfinite,
            "backend": simulator,
            "samples": [(float(y), [float(v) for v in x]) for x, y in zip(o.samples_x, o.samples_y)],
        })
    if generation == 0:
        population = new_members
    else:
        pool = run.population + new_members
        chosen = select_survivors(plan.rng, np.array([m.fitness for m in pool]), cfg.evolve.population, cfg.evolve.survivor_tournament)
        population = [pool[i] for i in chosen]
    run.population = population
    run.evaluations += sum(r["n_evaluations"] for r in rows)
    run.bodies += len(rows)
    run.next_generation = generation + 1
    fit = np.array([m.fitness for m in population])
    stats = {
        "evaluations": run.evaluations, "bodies": run.bodies,
        "best_fitness": float(fit.max()), "mean_fitness": float(fit.mean()), "median_fitness": float(np.median(fit)),
        "bound_hits": int(sum(m[3] for m in plan.meta)), "nonfinite": int(sum(r["nonfinite"] for r in rows)),
    }
    return GenerationRecord(generation, rows, [m.id for m in population], stats)


def commit_generation(run: RunState, plan: GenerationPlan, outcomes: list, backend_name: str | list[str], timing: dict) -> None:
    """Record the generation and write it in one transaction (`write_generation`)."""
    write_generation(run.db, record_generation(run, plan, outcomes, backend_name), timing)


def write_generation(db, record: GenerationRecord, timing: dict) -> None:
    """The generation's one transaction.  It is the only write a generation makes: a kill
    before it leaves the generation uncommitted (a resume computes it), a kill after it leaves
    it committed (a resume never computes it again), and nothing stands between the two."""
    db.commit_generation(record.generation, record.rows, record.population_ids, record.stats, timing)
    killpoints.reached("commit")


def row_backends(backend, bodies: list[Body], chunk: int) -> str | list[str]:
    """The simulator of each body when handles of ``chunk`` bodies were prepared from
    ``bodies`` in order: a hybrid backend's placement (GPU or MuJoCo C), else its name."""
    placement = getattr(backend, "placement", None)
    if placement is None:
        return backend.name
    from mjxevo.lifetime import chunk_slices  # JAX (via mjxevo.lifetime): loaded late on purpose, see learning_steps

    return [name for part in chunk_slices(len(bodies), chunk) for name in placement(bodies[part])]
