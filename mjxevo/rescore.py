"""Whole populations re-scored under the authors' physics (issue 36), for figure 3 and the
paper's claims.

The audit (`mjxevo.audit`) re-simulates a run's final top 10; the paper's figure 3 and rank
tests use a generation's *population mean* fitness, at the first generation with 100,000
function evaluations (SPEC 7).  So at the end of each run, with its audit, two populations
are simulated again by MuJoCo C, every member with its learned controller, under the
``reference`` preset (1 ms RK4, 100 Newton iterations; the run's terrain, body and spawn):

- ``claims``: the first generation whose cumulative evaluations reach
  ``CLAIMS_EVALUATIONS`` (figure 3's point), where the run got there;
- ``last``: the run's last generation.

The rows go to the run database's ``rescore`` and ``rescore_runs`` tables (mjxevo.store),
one transaction per finished simulation.  A re-score looks up the rows its generation
already has and simulates only the members that lack one, so a re-score killed at any point
and started again (a resumed run, `at_end`) gives the same rows and simulates no member
twice.  The report (`mjxevo.rescore_report`) reads them, and re-scores itself what a study's
figure 3 needs that no run stored (a study short of 100,000 evaluations: figure 3 then
falls back to the largest count every run reached).

Cost: one reference evaluation per member, 50 per population in paper.toml, i.e. 50 (B=1:
its claims generation is its last) or 100 (B=30, B=50) per run; bench/bench_rescore_cost.py
measures the CPU seconds per evaluation on a sample of evolved bodies (bench/RESULTS.md,
"Whole populations under reference").

`--audit off` (a run's or a study's) skips the re-score with the audit.

The hook: `RunEnd` (the audit and the re-score of every finished run, one object with the
`mjxevo.audit.Auditor` protocol: ``start`` / ``poll`` / ``close`` / ``close_pools``) and
`at_end` replace the Auditor and `audit.at_end` where a stream or a lockstep group ends its
runs.  `Rescorer.start` may be called for any run at any time: it does only what the run's
database lacks.

This module never imports JAX; the simulations run in MuJoCo C's pool workers
(`mjxevo.audit._timed_job`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sqlite3
import sys
import time
from dataclasses import dataclass

import numpy as np

from mjxevo.audit import Auditor, RunEndStage, RunPhysics, _settings_key, _timed_job, physics_of, pool_of
from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.control import hinge_genes
from mjxevo.sim.backends import cpu
from mjxevo.sim.backends.cpu import CpuJob, CpuPool

CLAIMS_EVALUATIONS = 100_000  # SPEC 7: figure 3 and the claims are taken after 100,000 function evaluations
PURPOSES = ("claims", "last")
# A test hook, read once per process: when this many simulations have finished in this process
# (their results in hand, the last one not yet stored), it kills itself with SIGKILL (what
# `kill -9` does), so that a test interrupts a re-score at a known member instead of guessing
# it from timing.
KILL_AFTER_ROWS_ENV = "MJXEVO_TEST_KILL_AFTER_RESCORE_ROWS"
DB_CATCH_UP_S = 60.0  # how long `close` waits for a stream's writer to commit a finished run's last generation


@dataclass(frozen=True)
class Member:
    individual_id: int
    position: int  # in the generation's population
    genotype: str  # Body.to_json()
    params: tuple  # the learned controller vector
    stored: float  # its fitness under the run's physics


# ---- what is re-scored ------------------------------------------------------------------------


def claims_generation(evaluations: list[tuple[int, int]], target: float = CLAIMS_EVALUATIONS) -> int | None:
    """The first generation whose cumulative evaluations reach ``target``, from (generation,
    evaluations) rows in generation order; None when none does."""
    return next((int(g) for g, ev in evaluations if ev is not None and ev >= target), None)


def targets(evaluations: list[tuple[int, int]], target: float = CLAIMS_EVALUATIONS) -> dict[int, str]:
    """{generation: purpose} a finished run re-scores: its claims generation where it has one,
    and its last generation ("claims+last" where they are the same)."""
    if not evaluations:
        return {}
    last = int(evaluations[-1][0])
    claims = claims_generation(evaluations, target)
    out = {last: "last"}
    if claims is not None:
        out[claims] = "claims+last" if claims == last else "claims"
    return dict(sorted(out.items()))


def population(conn: sqlite3.Connection, generation: int) -> list[Member]:
    """A generation's population (after selection), in its stored order."""
    rows = conn.execute(
        "SELECT p.position, i.id, i.genotype, i.learned_params, i.fitness FROM population p JOIN individuals i ON i.id = p.individual_id "
        "WHERE p.generation = ? ORDER BY p.position", (int(generation),)).fetchall()
    return [Member(int(i), int(pos), g, tuple(json.loads(p or "[]")), float("nan") if f is None else float(f)) for pos, i, g, p, f in rows]


def has_tables(conn: sqlite3.Connection) -> bool:
    """Whether the database has the rescore tables (one written before issue 36 opened read-only has not)."""
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    return {"rescore", "rescore_runs"} <= names


def stored_ids(conn: sqlite3.Connection, generation: int) -> set[int]:
    return {int(r[0]) for r in conn.execute("SELECT individual_id FROM rescore WHERE generation = ?", (int(generation),))}


def missing(conn: sqlite3.Connection, generation: int, members: list[Member]) -> list[Member]:
    """The members of ``generation`` that have no stored re-score yet (all of them at first)."""
    have = stored_ids(conn, generation)
    return [m for m in members if m.individual_id not in have]


def reference_job(phys: RunPhysics, m: Member) -> CpuJob:
    """The MuJoCo C job of one member under ``reference``: the model the audit's reference
    check builds (the run's body, terrain and spawn clearance), so an audited elite gets the
    same number here."""
    body = Body.from_json(m.genotype)
    genes = hinge_genes(body, np.asarray(m.params, dtype=float), phys.control.genes_per_set)
    xml = body_to_mjcf(body, phys.body, phys.terrain, phys.reference, phys.fitness.spawn_clearance)
    return CpuJob(xml, genes, body.neighbour_matrix(phys.control.neighbour_distance))


def settings_of(phys: RunPhysics, target: float) -> dict:
    return {"simulator": "mujoco", "claims_evaluations": float(target), "reference_physics": dataclasses.asdict(phys.reference),
            "own_physics": phys.own.name}


def row(m: Member, result: tuple) -> dict:
    fitness, _, cpu_s = result
    return {"individual_id": m.individual_id, "position": m.position, "stored": m.stored, "reference": float(fitness),
            "reference_cpu_s": float(cpu_s)}


def load(conn: sqlite3.Connection, generation: int) -> dict | None:
    """A stored re-score of ``generation``: {generation, purpose, members, rows (position
    order), complete, settings}; None when there is none."""
    if not has_tables(conn):
        return None
    head = conn.execute("SELECT purpose, members, settings FROM rescore_runs WHERE generation = ?", (int(generation),)).fetchone()
    if head is None:
        return None
    cols = ("individual_id", "position", "stored", "reference", "reference_cpu_s")
    rows = [dict(zip(cols, r)) for r in conn.execute(f"SELECT {', '.join(cols)} FROM rescore WHERE generation = ? ORDER BY position",
                                                     (int(generation),))]
    for r in rows:  # SQLite stores NaN as NULL
        for k in ("stored", "reference"):
            r[k] = float("nan") if r[k] is None else r[k]
    return {"generation": int(generation), "purpose": head[0], "members": int(head[1]), "rows": rows,
            "complete": len(rows) == int(head[1]), "settings": json.loads(head[2])}


# ---- running it -------------------------------------------------------------------------------


class _KillHook:
    """`KILL_AFTER_ROWS_ENV`: SIGKILL this process when that many simulations have finished (tests only)."""

    def __init__(self):
        value = os.environ.get(KILL_AFTER_ROWS_ENV)
        self.after = int(value) if value else None
        self.finished = 0

    def finish(self) -> None:
        self.finished += 1
        if self.after is not None and self.finished >= self.after:
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGKILL)


class Rescorer(RunEndStage):
    """Re-scores finished runs' populations (`targets`) under ``reference`` on MuJoCo C pools,
    in the background where the pool has worker processes, storing each member's row as its
    simulation finishes.  The protocol of `mjxevo.audit.Auditor`: ``start(state, backend)``
    when a run has finished, ``poll()`` now and then, ``close()`` at the end (waits).

    ``pools``: MuJoCo C pools by settings key to share (the Auditor's own); pools made here go
    there too, and whoever owns that dict closes them."""

    def __init__(self, workers: int | None = None, quiet: bool = True, pools: dict | None = None,
                 target: float = CLAIMS_EVALUATIONS):
        self.workers, self.quiet, self.target = workers, quiet, target
        self.pools = {} if pools is None else pools
        self.started: set[int] = set()
        self.waiting: list[tuple] = []  # (state, backend): finished, the database not yet caught up (a stream's writer)
        self.pending: list[dict] = []  # per member in flight: state, generation, member, handle
        self.simulated = 0  # members simulated by this process
        self._kill = _KillHook()

    def start(self, state, backend) -> None:
        if not self.claim(state):
            return
        if not self._caught_up(state):
            self.waiting.append((state, backend))
            return
        self._submit(state, backend)

    @staticmethod
    def _caught_up(state) -> bool:
        return state.db.last_complete_generation() == state.next_generation - 1

    def _pool(self, phys: RunPhysics, backend):
        key = _settings_key(phys.control, phys.fitness, phys.body.geometry.joint_range)
        pool = pool_of(backend)
        if pool is None or _settings_key(*pool.settings) != key:
            pool = self.pools.get(key) or self.pools.setdefault(
                key, CpuPool(phys.control, phys.fitness, phys.body.geometry.joint_range, self.workers))
        return pool

    def _submit(self, state, backend) -> None:
        conn = state.db.conn
        phys = physics_of(state.cfg.deterministic_dict())
        evaluations = conn.execute("SELECT generation, evaluations FROM generations ORDER BY generation").fetchall()
        plan = []
        for generation, purpose in targets(evaluations, self.target).items():
            members = population(conn, generation)
            state.db.plan_rescore(generation, purpose, len(members), settings_of(phys, self.target))
            plan += [(generation, m) for m in missing(conn, generation, members)]
        if not self.quiet:
            print(f"[rescore] {_name(state)}: {len(plan)} members to simulate under reference "
                  f"(generations {', '.join(f'{g} ({p})' for g, p in targets(evaluations, self.target).items())})",
                  file=sys.stderr, flush=True)
        if not plan:
            return
        pool = self._pool(phys, backend)
        workers = pool._ensure()
        if workers is None:  # one worker: in this process, now, a row stored after each simulation
            cpu._init_worker(pool.settings)
            for generation, m in plan:
                result = _timed_job(reference_job(phys, m))
                self._kill.finish()
                self._store(state, generation, m, result)
            return
        for generation, m in plan:
            self.pending.append({"state": state, "generation": generation, "member": m,
                                 "handle": workers.apply_async(_timed_job, (reference_job(phys, m),))})

    def _store(self, state, generation: int, m: Member, result: tuple) -> None:
        state.db.write_rescore_rows(generation, [row(m, result)])
        self.simulated += 1

    def poll(self, wait: bool = False) -> None:
        """Start the runs whose database caught up; store every simulation that is done
        (``wait``: all of them, each as it finishes)."""
        still = []
        for state, backend in self.waiting:
            if self._caught_up(state):
                self._submit(state, backend)
            else:
                still.append((state, backend))
        self.waiting = still
        # In the order submitted, up to the first not yet done: the pool's workers finish in any
        # order, and rows stored as they finish would leave two runs' tables in different row
        # orders (seen on a 16-core card machine, 2026-12-25: the only difference of two studies).
        done = 0
        for p in self.pending:
            if not (wait or p["handle"].ready()):
                break
            result = p["handle"].get()
            self._kill.finish()
            self._store(p["state"], p["generation"], p["member"], result)
            done += 1
        self.pending = self.pending[done:]

    def close(self) -> None:
        """Wait for the runs still behind (a stream's writer; at most `DB_CATCH_UP_S`) and for
        every simulation, storing each."""
        deadline = time.perf_counter() + DB_CATCH_UP_S
        while self.waiting and time.perf_counter() < deadline:
            self.poll()
            if self.waiting:
                time.sleep(0.05)
        for state, _ in self.waiting:  # left for the next resume or the report
            print(f"[rescore] {_name(state)}: its last generation was not in its database after {DB_CATCH_UP_S:.0f} s; "
                  "not re-scored now (a resume or the report does it)", file=sys.stderr, flush=True)
        self.waiting = []
        self.poll(wait=True)


def _name(state) -> str:
    return f"{state.folder.parent.name}/{state.folder.name}"


class RunEnd:
    """What a finished run owes before it is done with: its physics audit
    (`mjxevo.audit.Auditor`) and its populations re-scored (`Rescorer`), on the same MuJoCo C
    pools; the stage protocol of `mjxevo.stream.Stream` (``due``, ``start``, ``poll``,
    ``close``).  The audit's jobs go first (they are the shorter).  ``write``: how the audit
    reaches the database (a stream: through its writer, after the generation it audits); the
    re-score reads the database and waits until the run's last generation is in it."""

    def __init__(self, workers: int | None = None, quiet: bool = True, write=None):
        self.auditor = Auditor(workers, quiet, write=write)
        self.rescorer = Rescorer(workers, quiet, pools=self.auditor.own_pools)

    def due(self, state) -> bool:
        return self.auditor.due(state) or self.rescorer.due(state)

    def start(self, state, backend) -> None:
        self.auditor.start(state, backend)
        self.rescorer.start(state, backend)

    def poll(self, wait: bool = False) -> None:
        self.auditor.poll(wait)
        self.rescorer.poll(wait)

    def close(self) -> list:
        try:
            self.auditor.poll(wait=True)
            self.rescorer.close()
        finally:
            self.close_pools()
        return self.auditor.done

    def close_pools(self) -> None:
        self.auditor.close_pools()


def owed(conn: sqlite3.Connection, audit_mode: str) -> bool:
    """Whether a run whose generations are all committed still owes re-scored members: with
    ``audit_mode`` on, a member of a target generation (`targets`) without its row."""
    if audit_mode != "on":
        return False
    evaluations = conn.execute("SELECT generation, evaluations FROM generations ORDER BY generation").fetchall()
    if not evaluations:
        return False
    if not has_tables(conn):
        return True
    return any(missing(conn, g, population(conn, g)) for g in targets(evaluations))


def at_end(states: list, backends: list, workers: int | None = None, quiet: bool = True) -> list:
    """`mjxevo.audit.at_end` and the re-score: every finished run of ``states`` (each with its
    backend) with ``audit = "on"`` is audited where it has no stored audit and re-scored where
    its re-score lacks rows."""
    end = RunEnd(workers, quiet)
    for s, b in zip(states, backends):
        end.start(s, b)
    return end.close()
