"""python -m mjxevo.run: evolve bodies that learn to walk (the study's main job).

    python -m mjxevo.run --env hills --budget 30
    python -m mjxevo.run --env flat --budget 1 --seeds 0-4 --controllers 1,4,8 --out runs/flat-b1
    python -m mjxevo.run --out runs/flat-b1 --resume         # after a crash or kill -9

Each run (one seed x one controller count) writes ``OUT/c{C}-s{SEED}/run.sqlite`` (every
body ever evaluated, every generation's population; see mjxevo.store) and an orbax
checkpoint of its array state.  Runs of one invocation advance in lockstep and share
every batched rollout.  A run is determined by its config and seed: the EA's random
numbers for generation g come from (seed, g), each body's learning key from
(seed, g, index), so a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    backend: str = "auto"
    physics: str = C.DEFAULT_PHYSICS
    generations: int = 495
    body: C.BodyConfig = field(default_factory=C.BodyConfig)
    terrain: C.TerrainConfig = field(default_factory=C.TerrainConfig)
    control: C.ControlConfig = field(default_factory=C.ControlConfig)
    learn: C.LearnConfig = field(default_factory=C.LearnConfig)
    evolve: C.EvolveConfig = field(default_factory=C.EvolveConfig)
    fitness: C.FitnessConfig = field(default_factory=C.FitnessConfig)

    @property
    def name(self) -> str:
        return f"c{self.control.n_controllers}-s{self.seed}"

    def deterministic_dict(self) -> dict:
        """What decides the results (the backend is resolved before this is stored)."""
        d = dataclasses.asdict(self)
        d["config_version"] = C.CONFIG_VERSION
        d["physics_settings"] = dataclasses.asdict(C.physics_preset(self.physics))  # the preset's values, not only its name
        return d


def default_generations(budget: int) -> int:
    return 9995 if budget == 1 else 495


# ---- argument parsing ---------------------------------------------------------------------


def parse_int_list(text: str, flag: str) -> list[int]:
    """'0-4' or '0,2,5' or '3' -> list of ints."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                lo, hi = part.split("-", 1)
                out.extend(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected integers like 0-4 or 0,2,5") from None
    if not out or len(set(out)) != len(out):
        raise UsageError(f"{flag} {text!r}: expected distinct integers like 0-4 or 0,2,5")
    return out


def build_parser() -> argparse.ArgumentParser:
    from mjxevo.lifetime import LEARNERS
    from mjxevo.sim import BACKENDS

    p = argparse.ArgumentParser(prog="python -m mjxevo.run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML file with [body] [terrain] [learn] [evolve] [control] [fitness] tables and top-level flags")
    p.add_argument("--env", help=f"terrain: {', '.join(C.TERRAINS)} (default flat)")
    p.add_argument("--budget", type=int, help="evaluations per body's learning: 1, 30, 50, ... (default 30)")
    p.add_argument("--controllers", help="parameter sets per body, 1..8; a list like 1,4,8 batches several runs (default 1)")
    p.add_argument("--seed", type=int, help="seed of a single run (default 0)")
    p.add_argument("--seeds", help="several runs batched in one process, e.g. 0-4 or 0,3,7")
    p.add_argument("--generations", type=int, help="generations after the initial population (default 9995 for budget 1, else 495)")
    p.add_argument("--population", type=int, help="population size (default 50)")
    p.add_argument("--offspring", type=int, help="offspring per generation, even (default 10)")
    p.add_argument("--learner", help=f"lifetime learner: {', '.join(LEARNERS)} (default bo)")
    p.add_argument("--lamarckian", action="store_true", default=None, help="write learned controllers back into the genotype")
    p.add_argument("--backend", help=f"simulator: {', '.join(BACKENDS)} (default auto: mjx with a GPU/TPU, else mujoco)")
    p.add_argument("--physics", help=f"physics preset: {', '.join(C.PHYSICS_PRESETS)} (default {C.DEFAULT_PHYSICS})")
    p.add_argument("--hill-height", type=float, help="override the hills' height in m (paper 0.35; the authors' run simulated 0.1225)")
    p.add_argument("--max-modules", type=int, help="maximum body size, core included (default 30)")
    p.add_argument("--duration", type=float, help="simulated seconds per evaluation (default 30)")
    p.add_argument("--workers", type=int, help="CPU worker processes for the mujoco backend (default: all cores)")
    p.add_argument("--devices", type=int, help="accelerators the MJX batch is sharded over (default: all local ones)")
    p.add_argument("--out", type=Path, default=Path("runs/default"), help="output folder (default runs/default)")
    p.add_argument("--resume", action="store_true", help="continue the runs in --out from their last complete generation")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


_SECTION_TYPES = {
    "body": C.BodyConfig,
    "terrain": C.TerrainConfig,
    "control": C.ControlConfig,
    "learn": C.LearnConfig,
    "evolve": C.EvolveConfig,
    "fitness": C.FitnessConfig,
}
_TOP_LEVEL_FILE_KEYS = {"env", "budget", "controllers", "seed", "seeds", "generations", "population", "offspring", "learner", "lamarckian", "backend", "physics", "hill_height", "max_modules", "duration", "workers", "devices"}


def load_config_file(path: Path) -> dict:
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"--config {path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"--config {path}: not valid TOML ({e})") from None
    for key in data:
        if key not in _SECTION_TYPES and key not in _TOP_LEVEL_FILE_KEYS:
            raise UsageError(f"--config {path}: unknown key {key!r}; allowed: {', '.join(sorted(_TOP_LEVEL_FILE_KEYS | set(_SECTION_TYPES)))}")
    return data


def _section(cls, base, overrides: dict, where: str):
    try:
        merged = {**dataclasses.asdict(base), **overrides}
        return C.from_dict(cls, merged)
    except (TypeError, ValueError) as e:
        raise UsageError(f"{where}: {e}") from None


def configs_from_args(a: argparse.Namespace) -> tuple[list[RunConfig], dict]:
    """All runs this invocation asks for, validated; plus host-only options."""
    from mjxevo.lifetime import LEARNERS
    from mjxevo.sim import BACKENDS

    file = load_config_file(a.config) if a.config else {}

    def pick(name, default):
        v = getattr(a, name, None)
        return v if v is not None else file.get(name, default)

    env = pick("env", "flat")
    if env not in C.TERRAINS:
        raise UsageError(f"--env {env!r}: allowed {', '.join(C.TERRAINS)}")
    budget = int(pick("budget", 30))
    if budget < 1:
        raise UsageError(f"--budget {budget}: must be >= 1 (the study uses 1, 30, 50)")
    controllers_raw = pick("controllers", "1")
    controllers = parse_int_list(str(controllers_raw).strip("[]").replace(" ", ""), "--controllers")
    for c in controllers:
        if not 1 <= c <= 8:
            raise UsageError(f"--controllers {c}: allowed 1..8")
    if a.seeds is not None and a.seed is not None:
        raise UsageError("--seed and --seeds: give one of them")
    seeds_raw = a.seeds if a.seeds is not None else file.get("seeds")
    seeds = parse_int_list(str(seeds_raw).strip("[]").replace(" ", ""), "--seeds") if seeds_raw is not None else [int(pick("seed", 0))]
    if any(s < 0 for s in seeds):
        raise UsageError("--seed: must be >= 0")
    generations = int(pick("generations", default_generations(budget)))
    if generations < 0:
        raise UsageError(f"--generations {generations}: must be >= 0")
    population = int(pick("population", 50))
    if population < 2:
        raise UsageError(f"--population {population}: must be >= 2")
    offspring = int(pick("offspring", 10))
    if offspring < 2 or offspring % 2:
        raise UsageError(f"--offspring {offspring}: must be an even number >= 2")
    learner = pick("learner", "bo")
    if learner not in LEARNERS:
        raise UsageError(f"--learner {learner!r}: allowed {', '.join(LEARNERS)}")
    backend = pick("backend", "auto")
    if backend not in BACKENDS:
        raise UsageError(f"--backend {backend!r}: allowed {', '.join(BACKENDS)}")
    physics = pick("physics", C.DEFAULT_PHYSICS)
    if physics not in C.PHYSICS_PRESETS:
        raise UsageError(f"--physics {physics!r}: allowed {', '.join(C.PHYSICS_PRESETS)}")
    workers = pick("workers", None)
    if workers is not None and int(workers) < 1:
        raise UsageError(f"--workers {workers}: must be >= 1")

    body = _section(C.BodyConfig, C.BodyConfig(), file.get("body", {}), "[body]")
    max_modules = pick("max_modules", None)
    if max_modules is not None:
        if not body.initial_modules_max <= int(max_modules) <= 200:
            raise UsageError(f"--max-modules {max_modules}: allowed {body.initial_modules_max}..200")
        body = dataclasses.replace(body, max_modules=int(max_modules))
    terrain = _section(C.TerrainConfig, C.TerrainConfig(), {**file.get("terrain", {}), "name": env}, "[terrain]")
    hill = pick("hill_height", None)
    if hill is not None:
        if not 0 <= float(hill) <= 2:
            raise UsageError(f"--hill-height {hill}: allowed 0..2 m")
        try:
            terrain = dataclasses.replace(terrain, hill_height=float(hill))
        except ValueError as e:  # e.g. too steep for box-built hills
            raise UsageError(f"--hill-height {hill}: {e}") from None
    control = _section(C.ControlConfig, C.ControlConfig(), file.get("control", {}), "[control]")
    duration = pick("duration", None)
    if duration is not None:
        if not 0 < float(duration) <= 600:
            raise UsageError(f"--duration {duration}: allowed (0, 600] s")
        control = dataclasses.replace(control, duration=float(duration))
    lamarckian = bool(pick("lamarckian", False))
    learn = _section(C.LearnConfig, C.LearnConfig(), {**file.get("learn", {}), "budget": budget, "learner": learner, "lamarckian": lamarckian}, "[learn]")
    evolve = _section(C.EvolveConfig, C.EvolveConfig(), {**file.get("evolve", {}), "population": population, "offspring": offspring, "generations": generations}, "[evolve]")
    fitness = _section(C.FitnessConfig, C.FitnessConfig(), file.get("fitness", {}), "[fitness]")
    try:
        C.physics_preset(physics).substeps(control.control_dt)
    except ValueError as e:
        raise UsageError(f"--physics {physics}: {e}") from None

    runs = [
        RunConfig(
            seed=s, backend=backend, physics=physics, generations=generations, body=body, terrain=terrain,
            control=dataclasses.replace(control, n_controllers=c), learn=learn, evolve=evolve, fitness=fitness,
        )
        for c in controllers
        for s in seeds
    ]
    devices = pick("devices", None)
    if devices is not None and int(devices) < 1:
        raise UsageError(f"--devices {devices}: must be >= 1")
    return runs, {"workers": None if workers is None else int(workers), "devices": None if devices is None else int(devices)}


# ---- one run's state and persistence ----------------------------------------------------------


@dataclass
class Member:
    id: int
    body: Body
    fitness: float


class RunState:
    """One run: its database, its population, and where it is."""

    def __init__(self, cfg: RunConfig, folder: Path, resume: bool, resolved_backend: str):
        from mjxevo.store import RunDatabase

        self.cfg = cfg
        self.folder = folder
        self.db_path = folder / "run.sqlite"
        self.checkpoint_dir = folder / "checkpoint"
        stored = dict(cfg.deterministic_dict(), backend=resolved_backend)
        exists = self.db_path.exists()
        if exists and not resume:
            raise UsageError(f"--out: {folder} already holds a run; pass --resume to continue it, or choose another --out")
        folder.mkdir(parents=True, exist_ok=True)
        try:
            self.db = RunDatabase(self.db_path)
        except ValueError as e:
            raise UsageError(f"--resume: {self.db_path}: {e}") from None
        except Exception as e:  # sqlite3.DatabaseError: not a database, corrupt
            raise UsageError(f"--resume: {self.db_path} is not a readable run database ({e})") from None
        self.population: list[Member] = []
        self.next_generation = 0
        self.next_id = 0
        self.evaluations = 0
        self.bodies = 0
        self.checkpoint: dict | None = None
        previous = self.db.get_meta("config") if exists else None
        if previous is None:
            # The physics a run was simulated with, readable without parsing the config.
            self.db.write_meta(config=stored, seed=cfg.seed, physics=stored["physics_settings"], self_collision=cfg.body.self_collision)
            return
        old = json.loads(previous) if isinstance(previous, str) else previous
        if old.get("config_version") != C.CONFIG_VERSION:
            raise UsageError(f"--resume: {folder} was written by config version {old.get('config_version')}, this mjxevo reads version {C.CONFIG_VERSION}")
        diff = _first_difference(old, stored)
        if diff:
            raise UsageError(f"--resume: {folder} was run with a different config ({diff}); use the same flags or another --out")
        self._restore()

    def _restore(self) -> None:
        last_db = self.db.last_complete_generation()
        if last_db is None:
            return
        ckpt = latest_checkpoint(self.checkpoint_dir)
        if ckpt is None:
            raise UsageError(f"--resume: {self.checkpoint_dir} holds no readable checkpoint for a run with {last_db + 1} generations in its database")
        gen, state = ckpt
        last = min(gen, last_db)
        if gen > last_db:
            raise UsageError(f"--resume: checkpoint generation {gen} is newer than the database ({last_db}); the run folder is inconsistent")
        self.db.truncate_after(last)
        self.checkpoint = state
        rows = self.db.load_population(last)
        self.population = [Member(int(r["id"]), Body.from_json(r["genotype"]), float(r["fitness"])) for r in rows]
        stats = {s["generation"]: s for s in self.db.generation_stats()}[last]
        self.evaluations, self.bodies = int(stats["evaluations"]), int(stats["bodies"])
        self.next_id = self.db.max_individual_id() + 1
        self.next_generation = last + 1

    @property
    def done(self) -> bool:
        return self.next_generation > self.cfg.generations


RESUMABLE_CHANGES = {"generations"}  # a resumed run may be extended


def _first_difference(a, b, path="") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in RESUMABLE_CHANGES:
                continue
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return None if a == b else f"{path}: stored {a!r}, asked {b!r}"


def save_checkpoint(folder: Path, generation: int, state: dict) -> None:
    """Orbax checkpoint of the run's array state, written after the generation's commit."""
    import orbax.checkpoint as ocp

    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"gen-{generation:06d}"
    if target.exists():
        shutil.rmtree(target)
    ocp.PyTreeCheckpointer().save(target.absolute(), {k: np.asarray(v) for k, v in state.items()})
    for old in sorted(folder.glob("gen-*"))[:-2]:  # keep the newest two
        shutil.rmtree(old, ignore_errors=True)


def latest_checkpoint(folder: Path) -> tuple[int, dict] | None:
    import orbax.checkpoint as ocp

    for path in sorted(folder.glob("gen-*"), reverse=True):
        try:
            state = ocp.PyTreeCheckpointer().restore(path.absolute())
            return int(path.name.split("-")[1]), {k: np.asarray(v) for k, v in state.items()}
        except Exception:  # a partial or corrupt checkpoint: try the previous one
            continue
    return None


# ---- the evolutionary loop ---------------------------------------------------------------------


class Progress:
    def __init__(self, label: str, total_generations: int, quiet: bool):
        self.label, self.total, self.quiet = label, total_generations, quiet
        self.start = time.perf_counter()
        self.done_gens = 0

    def update(self, generation: int, evaluations: int, best: float, mean: float, evals_per_s: float) -> None:
        self.done_gens += 1
        if self.quiet:
            return
        elapsed = time.perf_counter() - self.start
        remaining = max(0, self.total - generation)
        eta = elapsed / self.done_gens * remaining
        print(
            f"[{self.label}] gen {generation}/{self.total} | evals {evaluations:,} | best {best:.3f} mean {mean:.3f} "
            f"| {evals_per_s:.1f} evals/s | ETA {_hms(eta)}",
            file=sys.stderr,
            flush=True,
        )


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def generation_rng(seed: int, generation: int) -> np.random.Generator:
    return np.random.default_rng([seed, generation, 0x45A])


def evaluate_group(backend, runs: list[RunState], bodies_per_run: list[list[Body]], generation: int) -> list[list]:
    """Learn every new body of every run in one batched pass; outcomes per run."""
    from mjxevo.lifetime import body_keys, learn_bodies

    bodies, keys = [], []
    for run, bodies_of_run in zip(runs, bodies_per_run):
        bodies.extend(bodies_of_run)
        keys.extend(body_keys(run.cfg.seed, generation, len(bodies_of_run)))
    context = [m.body for run in runs for m in run.population]
    outcomes = learn_bodies(backend, bodies, np.stack(keys), runs[0].cfg.learn, context)
    out, start = [], 0
    for bodies_of_run in bodies_per_run:
        out.append(outcomes[start : start + len(bodies_of_run)])
        start += len(bodies_of_run)
    return out


def step_generation(backend, runs: list[RunState], progress: Progress | None) -> None:
    """Advance every run (all at the same generation) by one generation and commit it."""
    from mjxevo.evolve import initial_population, make_offspring, select_survivors
    from mjxevo.lifetime import write_back

    generation = runs[0].next_generation
    t0 = time.perf_counter()
    compiles0 = backend.compiles
    plans = []
    for run in runs:
        cfg = run.cfg
        rng = generation_rng(cfg.seed, generation)
        if generation == 0:
            bodies = initial_population(rng, cfg.evolve.population, cfg.body, cfg.control.n_controllers)
            plans.append((rng, bodies, [(None, None, "initial", False)] * len(bodies)))
        else:
            fitness = np.array([m.fitness for m in run.population])
            offspring = make_offspring(
                rng, [m.body for m in run.population], fitness, cfg.body, cfg.evolve,
                mutate_genes=cfg.learn.learner == "evosearch",
            )
            meta = [(run.population[o.parents[0]].id, run.population[o.parents[1]].id, o.mutation, o.bound_hit) for o in offspring]
            plans.append((rng, [o.body for o in offspring], meta))
    outcomes = evaluate_group(backend, runs, [p[1] for p in plans], generation)
    wall = time.perf_counter() - t0
    n_evals_all = sum(len(o.samples_y) for outs in outcomes for o in outs)
    for run, (rng, bodies, meta), outs in zip(runs, plans, outcomes):
        cfg = run.cfg
        new_members, rows = [], []
        for body, (p1, p2, mutation, bound_hit), o in zip(bodies, meta, outs):
            stored_body = write_back(body, o.params) if cfg.learn.lamarckian else body
            member = Member(run.next_id, stored_body, o.fitness)
            run.next_id += 1
            new_members.append(member)
            rows.append({
                "id": member.id, "generation": generation, "parent1": p1, "parent2": p2, "mutation": mutation,
                "genotype": stored_body.to_json(), "n_modules": body.n_modules, "n_hinges": body.n_hinges,
                "learn_dim": int(len(o.params)), "fitness": o.fitness, "n_evaluations": int(len(o.samples_y)),
                "learned_params": [float(v) for v in o.params], "nonfinite": o.nonfinite,
                "backend": backend.name,
                "samples": [(float(y), [float(v) for v in x]) for x, y in zip(o.samples_x, o.samples_y)],
            })
        if generation == 0:
            population = new_members
        else:
            pool = run.population + new_members
            chosen = select_survivors(rng, np.array([m.fitness for m in pool]), cfg.evolve.population, cfg.evolve.survivor_tournament)
            population = [pool[i] for i in chosen]
        run.population = population
        run.evaluations += sum(r["n_evaluations"] for r in rows)
        run.bodies += len(rows)
        fit = np.array([m.fitness for m in population])
        stats = {
            "evaluations": run.evaluations, "bodies": run.bodies,
            "best_fitness": float(fit.max()), "mean_fitness": float(fit.mean()), "median_fitness": float(np.median(fit)),
            "bound_hits": int(sum(m[3] for m in meta)), "nonfinite": int(sum(r["nonfinite"] for r in rows)),
        }
        timing = {"wall_s": wall, "evals_per_s": n_evals_all / max(wall, 1e-9), "compiles": backend.compiles - compiles0}
        run.db.commit_generation(generation, rows, [m.id for m in population], stats, timing)
        save_checkpoint(run.checkpoint_dir, generation, backend_state(backend, generation))
        run.next_generation = generation + 1
    if progress is not None:
        best = max(max(m.fitness for m in r.population) for r in runs)
        mean = float(np.mean([np.mean([m.fitness for m in r.population]) for r in runs]))
        progress.update(generation, sum(r.evaluations for r in runs), best, mean, n_evals_all / max(wall, 1e-9))


def backend_state(backend, generation: int) -> dict:
    """Array state a resumed run needs to reproduce results: the MJX template."""
    state = {"generation": generation}
    sim = getattr(backend, "sim", None)
    if sim is not None and sim.template is not None:
        state.update(
            template_parents=np.array(sim.template.parents), template_slots=np.array(sim.template.geom_slots),
            tight_parents=np.array(sim._tight.parents), tight_slots=np.array(sim._tight.geom_slots),
            template_growths=sim.template_growths,
        )
    return state


def restore_backend(backend, state: dict | None) -> None:
    sim = getattr(backend, "sim", None)
    if sim is None or state is None or "template_parents" not in state:
        return
    from mjxevo.sim.template import Template

    sim.template = Template(tuple(int(v) for v in state["template_parents"]), tuple(int(v) for v in state["template_slots"]))
    sim._tight = Template(tuple(int(v) for v in state["tight_parents"]), tuple(int(v) for v in state["tight_slots"]))
    sim.template_growths = int(state["template_growths"])


# Below this many bodies per BO step, MuJoCo C on a GPU host's CPU cores beat MJX on its GPU
# in every measurement (bench/RESULTS.md, 16 cores vs an H200: 7-10x at 50 bodies, ~1.4x at
# 900 from the step latency; MJX ahead only from ~8192 bodies, and only on flat ground).
MJX_PAYS_FROM_BATCH = 4096


def backend_hint(asked: str, resolved: str, batch_size: int) -> str | None:
    """One line for the user when `auto` chose MJX for a batch where the CPU is faster."""
    if asked != "auto" or resolved != "mjx" or batch_size >= MJX_PAYS_FROM_BATCH:
        return None
    return (f"note: --backend auto chose MJX for {batch_size} bodies per BO step; on a 16-core GPU host MuJoCo C "
            f"was 7-10x faster than MJX at 50 bodies and ~1.4x at 900 (bench/RESULTS.md); "
            f"this machine has {os.cpu_count()} CPU cores: try --backend mujoco")


def run_group(runs_cfg: list[RunConfig], out: Path, resume: bool, workers: int | None = None, quiet: bool = False, devices: int | None = None) -> list[RunState]:
    """Run (or resume) several runs that share the same learning budget and terrain."""
    from mjxevo.sim import SimSettings, make_backend, resolve_backend

    first = runs_cfg[0]
    resolved = resolve_backend(first.backend)
    folders = [out / cfg.name for cfg in runs_cfg]
    runs = [RunState(cfg, folder, resume, resolved) for cfg, folder in zip(runs_cfg, folders)]
    settings = SimSettings(first.body, first.terrain, C.physics_preset(first.physics), first.control, first.fitness)
    try:
        backend = make_backend(resolved, settings, batch_size=first.evolve.offspring * len(runs), workers=workers, devices=devices)
    except ValueError as e:
        raise UsageError(str(e)) from None
    restore_backend(backend, next((r.checkpoint for r in runs if r.checkpoint is not None), None))
    hint = backend_hint(first.backend, resolved, backend.batch_size)
    if hint and not quiet:
        print(hint, file=sys.stderr)
    label = f"{first.terrain.name} B{first.learn.budget} {len(runs)} run{'s' if len(runs) > 1 else ''}"
    progress = Progress(label, first.generations, quiet)
    try:
        while not all(r.done for r in runs):
            g = min(r.next_generation for r in runs if not r.done)
            step_generation(backend, [r for r in runs if r.next_generation == g and not r.done], progress)
    finally:
        backend.close()
        for r in runs:
            r.db.close()
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        runs_cfg, host = configs_from_args(a)
        if a.resume and not a.out.exists():
            raise UsageError(f"--resume: {a.out} does not exist; run without --resume to start")
        runs = run_group(runs_cfg, a.out, a.resume, host["workers"], a.quiet, host["devices"])
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\ninterrupted: every completed generation is saved; continue with --out {a.out} --resume", file=sys.stderr)
        return 130
    if not a.quiet:
        for r in runs:
            print(f"{r.folder / 'run.sqlite'}: {r.next_generation} generations, {r.bodies} bodies, {r.evaluations} evaluations", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
