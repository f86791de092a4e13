"""A study that audits its own physics (issue 21).

Evolution is run under a cheap physics preset (the default `euler`: 5 ms semi-implicit
Euler); the paper's numbers are the authors' physics (`reference`: 1 ms RK4).  Whether the
cheap preset told the truth about what evolution found is measured here, on the run's own
result: at the end of a run (and by ``python -m mjxevo.report`` for a run that has no stored
audit, e.g. an unfinished one), the final population's top ``TOP`` individuals by stored
fitness, each with its learned controller, are simulated again with MuJoCo C

- ``replay``: under the run's own physics, exactly as evolved.  MuJoCo C is deterministic, so
  this must give the stored fitness; one that does not (by more than ``REPRODUCE_ABS`` +
  ``REPRODUCE_REL`` x |stored|) is *flagged*: a stored number that this code and physics do
  not reproduce (a bug, another MuJoCo version, a GPU backend that differs from MuJoCo C);
- ``own_perturbed``: under the run's own physics with the spawn ``PERTURBATION`` (1e-6 m)
  higher: how chaotic the selected gaits are under the physics they were selected in;
- ``reference``: under the ``reference`` preset: how much of their fitness the elites keep
  under the authors' physics, and how their ranks agree (Spearman).

The physics used is the one the run stored (``physics_settings``), not today's preset of
that name.  Every simulation's CPU seconds are measured in the worker that ran it, so the
audit states its own cost.  Results go to the run database's ``audit`` and ``audit_runs``
tables (mjxevo.store), keyed by the generation audited.

Cost (bench/RESULTS.md, issue 21, "The audit at the end of a run"): 10 reference
evaluations and 20 of the run's own preset, i.e. 110-190 own-preset evaluations (a reference
evaluation of an evolved 30-s gait costs 9-17 times an `euler` one; 25-40 CPU s in all); a
495-generation run of budget 30 makes 150,000 evaluations, budget 1 100,000: the audit is
0.1-0.2 % of a run.

This module never imports JAX, only MuJoCo C's simulator: `_timed_job` runs in the MuJoCo C
pool's worker processes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3
import sys
import time
from dataclasses import dataclass

import numpy as np

from mjxevo import config as C
from mjxevo import killpoints
from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.control import hinge_genes
from mjxevo.sim.backends import cpu
from mjxevo.sim.backends.cpu import CpuJob, CpuPool

TOP = 10  # elites audited per run
PERTURBATION = 1e-6  # m added to the spawn clearance
REFERENCE = "reference"
CHECKS = ("replay", "own_perturbed", "reference")
REPRODUCE_ABS, REPRODUCE_REL = 1e-3, 1e-3  # a replay further than 1 mm + 0.1 % from the stored fitness is flagged
MODES = ("on", "off")  # a run's and a study's --audit
REPORT_MODES = ("on", "all", "off")  # the report's: audit finished runs without one / also unfinished runs / none


# ---- what an audit simulates ---------------------------------------------------------------------


@dataclass(frozen=True)
class RunPhysics:
    """What a run's elites are simulated with, from its stored config."""

    body: C.BodyConfig
    terrain: C.TerrainConfig
    control: C.ControlConfig
    fitness: C.FitnessConfig
    own: C.PhysicsConfig
    reference: C.PhysicsConfig


def physics_of(config: dict) -> RunPhysics:
    """A stored run config (meta ``config``) -> the settings its audit simulates with.  The
    run's physics is the stored ``physics_settings`` where present (config version >= 3),
    else the preset of its name."""
    settings = config.get("physics_settings")
    own = C.PhysicsConfig(**settings) if settings else C.PHYSICS_PRESETS[config["physics"]]
    return RunPhysics(
        body=C.from_dict(C.BodyConfig, config["body"]),
        terrain=C.from_dict(C.TerrainConfig, config["terrain"]),
        control=C.from_dict(C.ControlConfig, config["control"]),
        fitness=C.from_dict(C.FitnessConfig, config["fitness"]),
        own=own,
        reference=C.PHYSICS_PRESETS[REFERENCE],
    )


@dataclass(frozen=True)
class Elite:
    individual_id: int
    rank: int  # 0: the fittest by stored fitness
    genotype: str  # Body.to_json()
    params: tuple  # the learned controller vector
    stored: float


def last_generation(conn: sqlite3.Connection) -> int | None:
    row = conn.execute("SELECT MAX(generation) FROM generations").fetchone()
    return None if row[0] is None else int(row[0])


def final_elites(conn: sqlite3.Connection, top: int = TOP) -> tuple[int | None, list[Elite]]:
    """(generation, its population's ``top`` fittest by stored fitness, population order on ties)."""
    generation = last_generation(conn)
    if generation is None:
        return None, []
    rows = conn.execute(
        "SELECT i.id, i.genotype, i.learned_params, i.fitness FROM population p JOIN individuals i ON i.id = p.individual_id "
        "WHERE p.generation = ? ORDER BY COALESCE(i.fitness, -1e300) DESC, p.position ASC LIMIT ?", (generation, int(top))).fetchall()
    return generation, [Elite(int(i), k, g, tuple(json.loads(p or "[]")), float("nan") if f is None else float(f))
                        for k, (i, g, p, f) in enumerate(rows)]


def jobs(phys: RunPhysics, elites: list[Elite]) -> dict[str, list]:
    """MuJoCo C jobs per check (`CHECKS`), one per elite, in elite order."""
    clearance = phys.fitness.spawn_clearance
    setups = {"replay": (phys.own, clearance), "own_perturbed": (phys.own, clearance + PERTURBATION), "reference": (phys.reference, clearance)}
    out: dict[str, list] = {c: [] for c in CHECKS}
    for e in elites:
        body = Body.from_json(e.genotype)
        genes = hinge_genes(body, np.asarray(e.params, dtype=float), phys.control.genes_per_set)
        neighbours = body.neighbour_matrix(phys.control.neighbour_distance)
        for check, (physics, spawn) in setups.items():
            out[check].append(CpuJob(body_to_mjcf(body, phys.body, phys.terrain, physics, spawn), genes, neighbours))
    return out


# ---- running the jobs on a MuJoCo C pool ---------------------------------------------------------


def _timed_job(job) -> tuple[float, bool, float]:
    """One rollout in a pool worker (`mjxevo.sim.backends.cpu`'s settings): fitness, non-finite, CPU s."""
    control, fitness_cfg, joint_range = cpu._WORKER_SETTINGS
    t0 = time.process_time()
    r = cpu.rollout(job, control, fitness_cfg, joint_range)
    return r.fitness, r.nonfinite, time.process_time() - t0


def _settings_key(control: C.ControlConfig, fitness: C.FitnessConfig, joint_range: float) -> tuple:
    """What a pool worker's rollout depends on besides the job (not the controller count, not
    the spawn: that is in the job's model)."""
    return (dataclasses.replace(control, n_controllers=1), fitness.fall_z, float(joint_range))


def pool_of(backend):
    """The MuJoCo C pool a run's backend has (MuJoCo C's own, MJX's or Warp's fallback), or None."""
    for b in (backend, getattr(backend, "fallback", None)):
        pool = getattr(b, "pool", None)
        if pool is not None and hasattr(pool, "settings"):
            return pool
    return None


def run_jobs(pool, joblist: list) -> tuple[np.ndarray, np.ndarray]:
    """(fitness, CPU s) of every job, over ``pool`` (a `mjxevo.sim.backends.cpu.CpuPool`), one job at a time
    per worker (the reference's jobs are long: no chunks)."""
    if not joblist:
        return np.zeros(0), np.zeros(0)
    workers = pool._ensure()
    if workers is None:  # a pool of one worker runs in this process, as CpuPool.map does
        cpu._init_worker(pool.settings)
        out = [_timed_job(j) for j in joblist]
    else:
        out = workers.map(_timed_job, joblist, chunksize=1)
    return np.array([o[0] for o in out], dtype=float), np.array([o[2] for o in out], dtype=float)


@dataclass
class Audit:
    """One run's audit: the elites and, per check, their fitness and CPU s (elite order)."""

    generation: int
    elites: list[Elite]
    fitness: dict  # check -> [n]
    cpu_s: dict  # check -> [n]
    settings: dict  # what was simulated (stored in audit_runs)
    wall_s: float = 0.0
    workers: int = 1

    def rows(self) -> list[dict]:
        return [{"individual_id": e.individual_id, "rank": e.rank, "stored": e.stored,
                 **{c: float(self.fitness[c][k]) for c in CHECKS}, **{f"{c}_cpu_s": float(self.cpu_s[c][k]) for c in CHECKS}}
                for k, e in enumerate(self.elites)]


def audit_settings(phys: RunPhysics, top: int) -> dict:
    return {"top": top, "perturbation_m": PERTURBATION, "simulator": "mujoco", "reproduce_tolerance": [REPRODUCE_ABS, REPRODUCE_REL],
            "own_physics": dataclasses.asdict(phys.own), "reference_physics": dataclasses.asdict(phys.reference)}


def run_audits(items: list[tuple[dict, sqlite3.Connection]], pools: list | None = None, workers: int | None = None,
               top: int = TOP) -> list[Audit | None]:
    """Audit the final population of each (stored config, database connection); None where a
    run has no generation.  ``pools[i]``: a MuJoCo C pool to use for item i (None: one made
    here, ``workers`` processes, shared by the items of the same settings and closed after).
    All jobs of one pool go in one map, the reference's (longest) first."""
    pools = list(pools) if pools is not None else [None] * len(items)
    plans, out = [], [None] * len(items)
    for i, (config, conn) in enumerate(items):
        generation, elites = final_elites(conn, top)
        if generation is None or not elites:
            continue
        phys = physics_of(config)
        pool = pools[i]
        key = _settings_key(phys.control, phys.fitness, phys.body.geometry.joint_range)
        if pool is not None and _settings_key(*pool.settings) != key:
            pool = None  # the backend's workers simulate other settings
        plans.append((i, generation, elites, phys, pool, key))
    made: dict[tuple, object] = {}
    try:
        by_pool: dict[int, list] = {}
        for plan in plans:
            i, generation, elites, phys, pool, key = plan
            if pool is None:
                pool = made.get(key) or made.setdefault(key, CpuPool(phys.control, phys.fitness, phys.body.geometry.joint_range, workers))
            by_pool.setdefault(id(pool), [pool, []])[1].append((plan, jobs(phys, elites)))
        for pool, members in by_pool.values():
            order = [(m, c) for c in ("reference", "own_perturbed", "replay") for m in range(len(members))]
            t0 = time.perf_counter()
            fitness, cpu_s = run_jobs(pool, [j for m, c in order for j in members[m][1][c]])
            wall = time.perf_counter() - t0
            start = 0
            results: dict = {}
            for m, c in order:
                n = len(members[m][1][c])
                results.setdefault(m, ({}, {}))
                results[m][0][c], results[m][1][c] = fitness[start : start + n], cpu_s[start : start + n]
                start += n
            total_cpu = float(cpu_s.sum()) or 1.0
            for m, ((i, generation, elites, phys, _, _), _) in enumerate(members):
                f, s = results[m]
                share = sum(float(v.sum()) for v in s.values()) / total_cpu  # of the map's wall time
                out[i] = Audit(generation, elites, f, s, audit_settings(phys, top), wall * share, pool.workers)
    finally:
        for pool in made.values():
            pool.close()
    return out


# ---- what an audit says --------------------------------------------------------------------------


def spearman(a, b) -> float:
    """Spearman's rho (average ranks for ties); NaN for fewer than 2 values or a constant side."""
    from scipy.stats import rankdata  # heavy (SciPy, ~1 s): loaded late on purpose, only when a report ranks audits

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) < 2 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("nan")
    ra, rb = rankdata(a), rankdata(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.clip(np.corrcoef(ra, rb)[0, 1], -1.0, 1.0))


def not_reproduced(stored, replay) -> np.ndarray:
    """Per elite: its replay under the run's own physics is not its stored fitness."""
    stored, replay = np.asarray(stored, dtype=float), np.asarray(replay, dtype=float)
    return ~(np.abs(replay - stored) <= REPRODUCE_ABS + REPRODUCE_REL * np.abs(stored))


def _kept(stored: np.ndarray, other: np.ndarray) -> tuple[float, float]:
    """(ratio of the means, median of the per-elite ratios over elites with stored > 0)."""
    mean = float(other.mean() / stored.mean()) if len(stored) and stored.mean() > 1e-9 else float("nan")
    pos = stored > 1e-9
    median = float(np.median(other[pos] / stored[pos])) if pos.any() else float("nan")
    return mean, median


def metrics(rows: list[dict]) -> dict:
    """What a run's audit rows (elite order) say."""
    stored = np.array([r["stored"] for r in rows], dtype=float)
    got = {c: np.array([r[c] for r in rows], dtype=float) for c in CHECKS}
    cpu = {c: np.array([r[f"{c}_cpu_s"] for r in rows], dtype=float) for c in CHECKS}
    ref_mean, ref_median = _kept(stored, got["reference"])
    own_mean, own_median = _kept(stored, got["own_perturbed"])
    bad = not_reproduced(stored, got["replay"])
    return {
        "elites": len(rows),
        "top_mean_stored": float(stored.mean()) if len(rows) else float("nan"),
        "top_mean_reference": float(got["reference"].mean()) if len(rows) else float("nan"),
        "kept_reference_mean": ref_mean, "kept_reference_median": ref_median,
        "rho_reference": spearman(stored, got["reference"]),
        "kept_own_perturbed_mean": own_mean, "kept_own_perturbed_median": own_median,
        "rho_own_perturbed": spearman(stored, got["own_perturbed"]),
        "not_reproduced": [int(rows[k]["individual_id"]) for k in np.flatnonzero(bad)],
        "max_replay_difference": float(np.max(np.abs(got["replay"] - stored))) if len(rows) else 0.0,
        "reference_cpu_s": float(cpu["reference"].sum()),
        "own_cpu_s": float(cpu["replay"].sum() + cpu["own_perturbed"].sum()),
        "reference_cpu_s_per_eval": float(cpu["reference"].mean()) if len(rows) else float("nan"),
        "own_cpu_s_per_eval": float(np.concatenate([cpu["replay"], cpu["own_perturbed"]]).mean()) if len(rows) else float("nan"),
    }


def load(conn: sqlite3.Connection, generation: int | None = None) -> dict | None:
    """A stored audit (of ``generation``; default the run's last complete generation):
    {generation, rows, settings, wall_s, workers}; None when there is none (databases written
    before issue 21 have no audit tables)."""
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not {"audit", "audit_runs"} <= tables:
        return None
    if generation is None:
        generation = last_generation(conn)
    head = conn.execute("SELECT settings, wall_s, workers FROM audit_runs WHERE generation = ?", (generation,)).fetchone()
    if head is None:
        return None
    cols = ["individual_id", "rank", "stored", *CHECKS, *(f"{c}_cpu_s" for c in CHECKS)]
    rows = [dict(zip(cols, r)) for r in conn.execute(f"SELECT {', '.join(cols)} FROM audit WHERE generation = ? ORDER BY rank", (generation,))]
    for r in rows:  # SQLite stores NaN as NULL
        for k in ("stored", *CHECKS):
            r[k] = float("nan") if r[k] is None else r[k]
    return {"generation": generation, "rows": rows, "settings": json.loads(head[0]), "wall_s": head[1], "workers": head[2]}


def owed(conn: sqlite3.Connection, audit_mode: str) -> bool:
    """Whether a run whose generations are all committed still owes its audit: ``audit_mode``
    (its config's ``audit``) is on and its last generation has none stored."""
    return audit_mode == "on" and last_generation(conn) is not None and load(conn) is None


def line(name: str, m: dict, settings: dict) -> str:
    """One line of what an audit says, for the end of a run."""
    own = settings["own_physics"]["name"]
    flag = (f"; NOT REPRODUCED under {own}: individuals {', '.join(map(str, m['not_reproduced']))} "
            f"(up to {m['max_replay_difference']:.3g} m off)") if m["not_reproduced"] else ""
    return (f"[audit] {name}: top {m['elites']} keep {percent_text(m['kept_reference_mean'])} of their fitness under reference "
            f"(median {percent_text(m['kept_reference_median'])}, Spearman {number_text(m['rho_reference'])}), "
            f"{percent_text(m['kept_own_perturbed_mean'])} under {own} +1e-6 m (Spearman {number_text(m['rho_own_perturbed'])}){flag}; "
            f"reference {m['reference_cpu_s']:.1f} CPU s")


def percent_text(v: float) -> str:
    """A ratio as a whole percentage; n/a where it is not a number (no elite audited)."""
    return "n/a" if v is None or not math.isfinite(v) else f"{100 * v:.0f} %"


def number_text(v: float) -> str:
    """A coefficient (Spearman) with two decimals; n/a where it is not a number."""
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.2f}"


# ---- the end of a run ----------------------------------------------------------------------------


def elites_of(state, top: int = TOP) -> tuple[int, list[Elite]]:
    """(generation, the ``top`` fittest of a run's current population by stored fitness,
    population order on ties), from a `mjxevo.run.RunState` in memory: in a stream the
    database may not hold the last generation yet (its writer thread is behind)."""
    pop = state.population
    order = sorted(range(len(pop)), key=lambda k: (-pop[k].fitness if math.isfinite(pop[k].fitness) else math.inf, k))[:top]
    return state.next_generation - 1, [Elite(int(pop[k].id), rank, pop[k].body.to_json(), tuple(pop[k].params), float(pop[k].fitness))
                                       for rank, k in enumerate(order)]


class RunEndStage:
    """What the stages a run owes at its end share (`Auditor`, `mjxevo.rescore.Rescorer`): each
    finished run with ``audit = "on"`` is started once (``started``: the ids of its states)."""

    started: set[int]

    def due(self, state) -> bool:
        """Whether ``state`` is a finished run this stage has not started (cheap: no database read)."""
        return state.done and getattr(state.cfg, "audit", "on") == "on" and id(state) not in self.started

    def claim(self, state) -> bool:
        """`due`, and if so ``state`` is started from now on."""
        if not self.due(state):
            return False
        self.started.add(id(state))
        return True


class Auditor(RunEndStage):
    """Audits finished runs on the MuJoCo C pools of their backends, in the background where
    the pool has worker processes (its jobs queue behind and between the backend's own: on a
    GPU backend the fallback pool is idle, so the audit is nearly free there), and stores
    each result in its run's database once it is done.

    ``start(state, backend)`` when a run has finished (``due(state)`` says whether it has);
    ``poll()`` now and then stores the audits that are done; ``close()`` waits for the rest and
    stores them.  A run whose config has ``audit = "off"``, or whose final generation has a
    stored audit, is skipped, so an audit a kill left undone is done by the resume and one it
    left stored is never done again.  ``write(state, fn)`` writes ``fn(db)`` into the run's
    database (default: at once, through ``state.db``; a stream: through its writer thread, after
    the run's last generation, so that no audit is on disk before the generation it audits)."""

    def __init__(self, workers: int | None = None, quiet: bool = True, top: int = TOP, write=None):
        self.workers, self.quiet, self.top = workers, quiet, top
        self.write = write or (lambda state, fn: fn(state.db))
        self.pending: list[dict] = []
        self.started: set[int] = set()
        self.own_pools: dict[tuple, object] = {}
        self.done: list[Audit] = []

    def start(self, state, backend) -> None:
        if not self.claim(state):
            return
        generation, elites = elites_of(state, self.top)
        if not elites or load(state.db.conn, generation) is not None:
            return
        phys = physics_of(state.cfg.deterministic_dict())
        key = _settings_key(phys.control, phys.fitness, phys.body.geometry.joint_range)
        pool = pool_of(backend)
        if pool is None or _settings_key(*pool.settings) != key:
            pool = self.own_pools.get(key) or self.own_pools.setdefault(
                key, CpuPool(phys.control, phys.fitness, phys.body.geometry.joint_range, self.workers))
        per_check = jobs(phys, elites)
        order = ("reference", "own_perturbed", "replay")  # the longest first
        joblist = [j for c in order for j in per_check[c]]
        t0 = time.perf_counter()
        workers = pool._ensure()
        if workers is None:  # one worker: in this process, now
            cpu._init_worker(pool.settings)
            handle = []
            for j in joblist:
                handle.append(_timed_job(j))
                killpoints.reached("audit-job")
        else:
            handle = workers.map_async(_timed_job, joblist, chunksize=1)
        killpoints.reached("audit-started")
        self.pending.append({"state": state, "generation": generation, "elites": elites, "settings": audit_settings(phys, self.top),
                             "order": order, "handle": handle, "t0": t0, "workers": pool.workers})

    def poll(self, wait: bool = False) -> None:
        """Store every audit that is done (``wait``: all of them)."""
        still = []
        for p in self.pending:
            h = p["handle"]
            if isinstance(h, list) or wait or h.ready():
                self._store(p, h if isinstance(h, list) else h.get())
            else:
                still.append(p)
        self.pending = still

    def _store(self, p: dict, out: list) -> None:
        n = len(p["elites"])
        fitness = {c: np.array([o[0] for o in out[k * n : (k + 1) * n]], dtype=float) for k, c in enumerate(p["order"])}
        cpu_s = {c: np.array([o[2] for o in out[k * n : (k + 1) * n]], dtype=float) for k, c in enumerate(p["order"])}
        a = Audit(p["generation"], p["elites"], fitness, cpu_s, p["settings"], time.perf_counter() - p["t0"], p["workers"])
        state = p["state"]

        def write(db):
            db.write_audit(a.generation, a.rows(), a.settings, a.wall_s, a.workers)
            killpoints.reached("audit-stored")

        self.write(state, write)
        self.done.append(a)
        if not self.quiet:
            print(line(f"{state.folder.parent.name}/{state.folder.name}", metrics(a.rows()), a.settings), file=sys.stderr, flush=True)

    def close(self) -> list[Audit]:
        """Wait for the audits still running, store them, close the pools made here."""
        try:
            self.poll(wait=True)
        finally:
            self.close_pools()
        return self.done

    def close_pools(self) -> None:
        for pool in self.own_pools.values():
            pool.close()
        self.own_pools.clear()


def at_end(states: list, backends: list, workers: int | None = None, quiet: bool = True) -> list[Audit]:
    """Audit every finished run of ``states`` (`mjxevo.run.RunState`, each with its backend)
    that has ``audit = "on"`` and no stored audit of its final generation, on the backends'
    MuJoCo C pools, and store the results in each run's database."""
    auditor = Auditor(workers, quiet)
    for s, b in zip(states, backends):
        auditor.start(s, b)
    return auditor.close()
