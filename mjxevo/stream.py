"""One stream for a whole study: every run in flight shares each rollout.

`mjxevo.run.group.run_group` advances runs of one terrain and budget in lockstep, and a study
used to run its groups one after another, so its wall time was the sum of the groups'
sequential BO steps.  A `Stream` keeps every run of a study in flight in one process.
At every *step* it collects each run's pending evaluations (the next BO step of each chunk
of each run's current generation: a B=1 run's whole generation, a B=30 run's 17th BO
step, a chunk of an initial population; a chunk's first step of B >= 20 holds its bodies'
Latin-hypercube rows, all of them, so a generation of B=30 takes 28 steps, of B=50 46:
`lifetime.learning_steps`) and hands them to the backend in ONE
`evaluate_many` call, i.e. one rollout of up to hundreds of bodies.  Runs with fewer
sequential steps per generation advance more generations meanwhile; nothing waits for
the slowest run but the end of the study.

What a run computes does not depend on what else is in the stream:
- each run learns in chunks of its own ``offspring`` bodies (the batch it has when run
  alone on one device), in a learner state of that size (`lifetime.chunk_learning`), so
  its BO arithmetic is the one it has alone;
- the EA's random numbers and the learning keys come from (seed, generation, index);
- MuJoCo C simulates each body on its own model and terrain.
So with MuJoCo C a run in a stream writes the same database, row for row, as the same run
alone (`python -m mjxevo.run --seed S --controllers C ...`), and a killed stream resumed
(`mjxevo.study --resume`) writes the same databases as an uninterrupted one.  With MJX
every body is written into a template shared by the stream's runs; its physics depends on
the template's padding within the padding tolerance (docs/design.md), so MJX results
depend on the stream's composition and schedule in the last digits, as they depend on a
lockstep group's composition.

The schedule is deterministic (no timing decides anything): runs are visited in a fixed
order, a generation is planned as soon as the previous one is committed, and a step
evaluates everything pending.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from mjxevo import killpoints
from mjxevo.rescore import RunEnd  # each finished run's physics audit and re-scored populations, in the background on its backend's MuJoCo C pool
from mjxevo.run.backends import build_backends, restore_backend, stream_backends
from mjxevo.run.config import RunConfig
from mjxevo.run.generation import GenerationPlan, GenerationRecord, commit_generation, evaluations_per_body, learning_steps, plan_generation, record_generation, row_backends, write_generation
from mjxevo.run.growths import GrowthLog
from mjxevo.run.progress import hms
from mjxevo.run.state import RunState
from mjxevo.sim.backends.template_backend import submit_together
from mjxevo.store import RunDatabase
from mjxevo.stream_progress import PROGRESS_INTERVAL, StreamProgress  # run_stream reads PROGRESS_INTERVAL here (tests set it)



@dataclass
class _Chunk:
    bodies: list
    handle: object
    learning: object  # lifetime.ChunkLearning
    last_step: int  # its steps all told: the step with which its learning ends (`lifetime.learning_steps`)
    request: object | None = None  # the vectors it waits to have evaluated (a lifetime.Proposal)
    outcomes: list | None = None
    steps: int = 0  # steps done
    evaluated: int = 0  # evaluations done per body (an LHS step does several)
    replayed: bool = False  # of a committed generation: it only takes its steps (see `Stream`, "Resume")


@dataclass
class _Flight:
    """A run's generation in flight."""

    plan: GenerationPlan | None  # None: a committed generation, replayed
    chunks: list[_Chunk]
    started: float
    evaluations0: int  # the stream's evaluation count when it started
    compiles0: int


@dataclass
class StreamRun:
    """A run of the stream: its state on disk and in memory, and its backend."""

    state: RunState
    backend: object
    flight: _Flight | None = None
    deferred: bool = False  # its next generation starts beside the next rollout (`Stream._slack`)
    held: int = -1  # the generation whose population ``state`` holds (a replay reads them back only when needed)

    def replays(self, generation: int) -> bool:
        """Whether ``generation`` is committed (a resume takes its steps, never computes it)."""
        return generation <= self.state.committed

    @property
    def evals_per_body(self) -> int:
        return evaluations_per_body(self.state.cfg.learn)

    @property
    def steps_per_body(self) -> int:
        """Sequential steps of a generation (`lifetime.learning_steps`: B=30 28, B=50 46)."""
        return learning_steps(self.state.cfg.learn)

    def remaining_steps(self) -> int:
        """Sequential steps this run still needs (its generations one after another; the
        chunks of one generation run side by side)."""
        cfg = self.state.cfg
        left = max(0, cfg.generations + 1 - self.state.next_generation) * self.steps_per_body
        if self.flight is not None:
            left -= min(self.steps_per_body, self.flight_steps_done())
        return left

    def remaining_generations(self) -> int:
        return max(0, self.state.cfg.generations + 1 - self.state.next_generation)

    def width(self) -> int:
        """Bodies it has in a step: its generation's chunks (all of generation 0 at once)."""
        if self.flight is not None:
            return sum(len(c.bodies) for c in self.flight.chunks if c.outcomes is None)
        cfg = self.state.cfg.evolve
        return cfg.population if self.state.next_generation == 0 else cfg.offspring

    def flight_steps_done(self) -> int:
        return max((c.steps for c in self.flight.chunks), default=0) if self.flight else 0

    def remaining_evaluations(self) -> int:
        cfg = self.state.cfg
        planned = cfg.evolve.population + cfg.evolve.offspring * cfg.generations
        return max(0, planned * self.evals_per_body - self.state.evaluations - self.flight_evaluations())

    def flight_evaluations(self) -> int:
        return sum(c.evaluated * len(c.bodies) for c in self.flight.chunks) if self.flight else 0


class Writer:
    """Writes each committed generation (one database transaction) on one background thread,
    in order, while the main thread goes on with the next steps.

    A stream commits dozens of generations per step (every B=1 run, every step); a
    `synchronous=FULL` transaction costs a few ms (bench/RESULTS.md), which in the main thread
    would add up each step.  Here they overlap the next rollouts.  A kill leaves the
    generations whose transactions were done committed and the rest uncommitted; a resume
    computes only those (`Stream`, "Resume").  What a run writes after a generation (its
    audit: `call`) goes through the same queue, so it is never on disk before that
    generation.  The thread writes through its own connection to each database.
    """

    def __init__(self, max_pending: int = 256):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="writer")
        self._pending: deque[Future] = deque()
        self._dbs: dict[Path, object] = {}  # the thread's connections
        self.max_pending = max_pending
        self.busy_seconds = 0.0  # time the thread spent writing

    def submit(self, run: RunState, record: GenerationRecord, timing: dict) -> None:
        self.call(run, lambda db: write_generation(db, record, timing))

    def call(self, run: RunState, write) -> None:
        """``write(db)`` on the thread, with its connection to ``run``'s database, after every
        write submitted before it."""
        while self._pending and (self._pending[0].done() or len(self._pending) >= self.max_pending):
            self._pending.popleft().result()  # re-raises a failed write here, in the main thread
        self._pending.append(self._pool.submit(self._write, run.db_path, write))

    def _write(self, db_path: Path, write) -> None:
        t0 = time.perf_counter()
        db = self._dbs.get(db_path)
        if db is None:
            db = self._dbs[db_path] = RunDatabase(db_path)
        write(db)
        self.busy_seconds += time.perf_counter() - t0

    def close(self) -> None:
        """Wait for every write (re-raising the first failure), then close the connections."""
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            self._pool.submit(self._close_dbs).result()
            self._pool.shutdown(wait=True)

    def _close_dbs(self) -> None:
        for db in self._dbs.values():
            db.close()
        self._dbs.clear()


class Stream:
    """Every run of a study in flight; one `submit` per backend per step.

    A step: the generations that must start now are planned and prepared; every pending
    chunk is submitted (one rollout per backend); while the device runs, the runs with
    slack plan and prepare their next generation (`_slack`); then the results are read,
    each chunk's learner advances, and finished generations are committed (the writer
    thread writes them).  A learner's tell and next propose are dispatched, not waited
    for: they compute on the device while the host commits and plans, and the next step
    waits for them only when it submits (`lifetime.Proposal`).  Which run starts when is a function of the runs' states alone,
    never of timing, so a run computes what it computes in any stream of the same runs.

    Resume.  A resumed stream runs the study's schedule again from its first step, every run
    from generation 0, and computes only what no database holds.  A committed generation is
    *replayed*: it takes the steps it took (the schedule is a function of the runs' step
    counts, so every run stands where it stood at every step), submits nothing, and at its
    end the run reads its population back from its database, only when something needs it
    (a computed generation's planning, or the context a template grows for).  So:
    - no committed generation is computed again, and none of its rows is written again;
    - every computed generation starts at the step it started at in the uninterrupted study,
      beside the same runs, which stand where they stood;
    - a template backend's template grows exactly as it grew there: the growths the replayed
      generations made are read from its growth log (`growth_logs`, `mjxevo.run.growths`) at
      the moment they were made, the computed generations grow it themselves.
    Replayed steps cost a few loops over the runs; nothing is simulated or learned in them.

    What a run owes after its generations (`stages`: its audit; any stage with ``due(state)``,
    ``start(state, backend)``, ``poll()`` and ``close()``) is asked after every commit, replayed
    ones included: a stage that finds its work not yet stored does it, so a resume pays what
    a kill left owed.
    """

    def __init__(self, runs: list[StreamRun], progress: StreamProgress | None = None, writer: Writer | None = None,
                 overlap: bool = True, growth_logs: dict | None = None, stages: tuple = ()):
        self.runs = runs
        self.backends = _distinct([r.backend for r in runs])
        self.progress = progress
        self.writer = writer  # None: write in the main thread (`run.commit_generation`)
        self.overlap = overlap  # runs with slack start their generations beside the rollouts
        self.growth_logs = growth_logs or {}  # id(backend) -> its template's `GrowthLog`
        self.stages = tuple(stages)  # what a run owes after a generation (see the class docstring)
        self.steps = 0
        self.evaluations = 0
        self.last_rows = 0
        self.device_seconds = 0.0  # how long the backends' devices (or pools) were busy
        self.load_seconds = 0.0  # of which the devices spent loading rows (MuJoCo Warp: set_const included)
        self._phase = "starting"
        self._in_flight: list = []  # the submissions of the step under way
        self._submitted = False  # a rollout was handed to a backend in this process
        # Seconds by kind, reported at the end: planning (EA), preparing bodies, learning (BO
        # propose/tell), evaluating (waiting for the backends), committing (recording; the
        # writer's time is its own); "beside" is planning and preparing while a rollout ran.
        self.seconds = dict.fromkeys(("plan", "prepare", "learn", "evaluate", "commit", "beside"), 0.0)

    def doing(self) -> str:
        """What the step under way is doing (for progress lines during long steps)."""
        if self._in_flight:
            done = sum(s.evaluated() for s in self._in_flight)
            total = sum(s.bodies for s in self._in_flight)
            return f"{self._phase}, {done:,}/{total:,} bodies evaluated"
        return self._phase

    # ---- one step ---------------------------------------------------------------------------
    def step(self) -> bool:
        """Start what must start, evaluate everything pending once (starting the runs with
        slack meanwhile), commit what finished.  Returns False when every run is done."""
        from mjxevo.lifetime import joined, learn_together  # JAX (via mjxevo.lifetime, ~2 s): loaded late on purpose, so that a study's --help and its Ray driver never import it

        t_step = time.perf_counter()
        self._start_generations([r for r in self.runs if r.flight is None and not r.state.done and not r.deferred], phase=0)
        live = [r for r in self.runs if r.flight is not None]
        if not live:
            if any(r.deferred and not r.state.done for r in self.runs):  # only deferred runs are left
                for r in self.runs:
                    r.deferred = False
                return self.step()
            return False
        rows = 0
        self._phase = f"step {self.steps + 1:,}"
        t0 = time.perf_counter()
        asked = []
        for backend in self.backends:
            pending = [c for r in live if r.backend is backend for c in r.flight.chunks if c.request is not None]
            if pending:
                t_wait = time.perf_counter()
                # Waits for the learners' proposals; a chunk's LHS step is one request per row.
                requests = [req for c in pending for req in c.request.requests(c.handle)]
                self.seconds["learn"] += time.perf_counter() - t_wait
                asked.append((pending, backend, requests))
        # Every backend's rollout started at once (MuJoCo Warp's programs side by side: `submit_together`).
        submitted = list(zip([p for p, _, _ in asked], submit_together([(b, reqs) for _, b, reqs in asked])))
        if submitted and not self._submitted:
            self._submitted = True
            killpoints.reached("first-step")
        self._in_flight = [s for _, s in submitted]
        t1 = time.perf_counter()
        beside = [r for r in self.runs if r.flight is None and not r.state.done and r.deferred]
        if beside:  # host work while the devices run
            self._start_generations(beside, phase=1)
            for r in beside:
                r.deferred = False
        t2 = time.perf_counter()
        self.seconds["beside"] += t2 - t1
        for pending, sub in submitted:
            t3 = time.perf_counter()
            flat = iter(sub.result())
            results = [joined([next(flat) for _ in range(c.request.rows)]) for c in pending]  # per chunk again
            t4 = time.perf_counter()
            self.seconds["evaluate"] += t4 - t3
            self.device_seconds += device_time_added(sub)
            self.load_seconds += getattr(sub, "load_seconds", 0.0)
            # The chunks whose learning ends now first: reading their outcomes off the device
            # waits for what was dispatched before them.  The others keep their results in their
            # next step (`lifetime.LearnerStep`), dispatched below for all chunks at once; the next
            # step waits for them when it submits (`Proposal.vectors`).
            done = [k for k, c in enumerate(pending) if c.steps + 1 >= c.last_step]
            for k in done + [k for k, c in enumerate(pending) if c.steps + 1 < c.last_step]:
                rows += len(pending[k].request)
                self._advance(pending[k], results[k])
            self.seconds["learn"] += time.perf_counter() - t4
        # Every chunk's next tell + propose dispatched at once (stacked on an accelerator), computing
        # while the host commits, plans and prepares.
        t5 = time.perf_counter()
        learn_together([c.request for r in live if r.flight is not None for c in r.flight.chunks])
        self.seconds["learn"] += time.perf_counter() - t5
        self.seconds["evaluate"] += t1 - t0
        self._in_flight = []
        for r in live:  # a replayed generation takes its step as it did (see "Resume")
            for c in r.flight.chunks:
                if c.replayed:
                    c.steps += 1
                    c.outcomes = [] if c.steps >= c.last_step else None
        self.steps += 1
        self.evaluations += rows
        self.last_rows = rows
        finished = [r for r in live if all(c.outcomes is not None for c in r.flight.chunks)]
        for r in finished:
            self._commit(r)
        chain = self._chain()  # the same for every run below: a deferral changes no run's remaining steps
        for r in finished:
            r.deferred = self.overlap and not r.state.done and self._slack(r, chain)
        self._phase = "between steps"
        if self.progress is not None and submitted:  # a step that only replays is no step's cost
            self.progress.step_done(self, rows, time.perf_counter() - t_step)
        return True

    def _chain(self) -> int:
        """The stream's longest remaining chain of steps (`_slack`)."""
        return max((r.remaining_steps() for r in self.runs if not r.state.done), default=0)

    def _slack(self, run: StreamRun, chain: int | None = None) -> bool:
        """Whether ``run`` can start its next generations one step late (planned and prepared
        beside a rollout) without becoming the stream's longest chain: its remaining steps,
        one more per remaining generation, stay within the longest remaining chain."""
        chain = self._chain() if chain is None else chain
        return run.remaining_steps() + run.remaining_generations() <= chain

    def run(self) -> None:
        if self.progress is not None:
            self.progress.stream = self
            self.progress.start_ticker()
        while self.step():
            pass

    # ---- pieces -----------------------------------------------------------------------------
    def _start_generations(self, starting: list[StreamRun], phase: int) -> None:
        """Start the next generation of each of ``starting`` (at ``phase`` 0 of this step: before
        its rollout; 1: beside it): a committed one is replayed, the others are planned, their
        bodies prepared (a template grows for them) and their learners started."""
        from mjxevo.lifetime import chunk_learning, chunk_slices  # JAX (via mjxevo.lifetime, ~2 s): loaded late on purpose, so that a study's --help and its Ray driver never import it

        if not starting:
            return
        t0 = time.perf_counter()
        computed = [r for r in starting if not r.replays(r.state.next_generation)]
        computing = {id(r) for r in computed}
        for r in starting:
            if r.replays(r.state.next_generation):
                r.flight = _Flight(None, [_Chunk([], None, None, learning_steps(r.state.cfg.learn), replayed=True)], t0,
                                   self.evaluations, 0)
        if not computed:
            return
        at = (self.steps, phase)  # when, in the study's schedule (the growth log's clock)
        backends = _distinct([r.backend for r in computed])
        grown = {}
        for b in backends:
            log = self.growth_logs.get(id(b))
            if log is not None:
                grown[id(b)] = log.sim.template_growths
                log.replay(at)  # what the replayed generations grew it to by now
        for r in self.runs:  # the populations a template grows for, and the computed runs' own
            if any(r.backend is b for b in backends):
                self._hold(r)
        plans = {}
        for r in starting:
            self._phase = f"planning generations: {len(plans)}/{len(computed)} runs"
            if id(r) in computing or (r.state.next_generation == 0 and any(r.backend is b for b in backends)):
                plans[id(r)] = plan_generation(r.state)  # a replayed generation 0's bodies: context only
        t1 = time.perf_counter()
        self.seconds["plan"] += t1 - t0
        # What a template backend grows for: every population it serves, and the initial
        # populations starting now (so that all generation-0 chunks grow it once).
        context = {id(b): [m.body for r in self.runs if r.backend is b for m in r.state.population] for b in backends}
        for r in starting:
            if id(r) in plans and plans[id(r)].generation == 0:
                context[id(r.backend)].extend(plans[id(r)].bodies)
        for k, r in enumerate(computed):
            plan = plans[id(r)]
            self._phase = f"preparing bodies: {k}/{len(computed)} runs"
            size = r.state.cfg.evolve.offspring  # the chunk a run has alone: see the module docstring
            chunks = []
            for part in chunk_slices(len(plan.bodies), size):
                bodies = plan.bodies[part]
                handle = r.backend.prepare(bodies, context[id(r.backend)], r.state.cfg.terrain)
                chunks.append(_Chunk(bodies, handle, chunk_learning(bodies, plan.keys[part], r.state.cfg.learn, size),
                                     learning_steps(r.state.cfg.learn)))
            r.flight = _Flight(plan, chunks, time.perf_counter(), self.evaluations, _compiles(r.backend))
        for b in backends:
            if id(b) in grown:
                self.growth_logs[id(b)].record(at, grown[id(b)])  # on disk before any rollout uses it
        t2 = time.perf_counter()
        for r in computed:
            for c in r.flight.chunks:
                self._advance(c, None)
        self.seconds["prepare"] += t2 - t1
        self.seconds["learn"] += time.perf_counter() - t2

    @staticmethod
    def _hold(r: StreamRun) -> None:
        """Have ``r.state`` hold the population it stands at (a replayed run's is read back)."""
        current = r.state.next_generation - 1
        if r.held != current:
            r.state.load(current)
            r.held = current

    @staticmethod
    def _advance(chunk: _Chunk, result) -> None:
        """Send a chunk its results (None: start it); keep its next request or its outcomes."""
        if result is not None:
            chunk.steps += 1
            chunk.evaluated += chunk.request.rows
        try:
            chunk.request = next(chunk.learning) if result is None else chunk.learning.send(result)
        except StopIteration as done:
            chunk.request, chunk.outcomes = None, done.value

    def _commit(self, r: StreamRun) -> None:
        t0 = time.perf_counter()
        f = r.flight
        r.flight = None
        if f.plan is None:  # replayed: its rows are in the database, read back when needed (`_hold`)
            r.state.next_generation += 1
        else:
            wall = time.perf_counter() - f.started
            timing = {"wall_s": wall, "evals_per_s": (self.evaluations - f.evaluations0) / max(wall, 1e-9),
                      "compiles": _compiles(r.backend) - f.compiles0}
            outcomes = [o for c in f.chunks for o in c.outcomes]
            names = [n for c in f.chunks for n in _names(row_backends(r.backend, c.bodies, len(c.bodies)), len(c.bodies))]
            if self.writer is None:
                commit_generation(r.state, f.plan, outcomes, names, timing)
            else:
                self.writer.submit(r.state, record_generation(r.state, f.plan, outcomes, names), timing)
            r.held = f.plan.generation
        for stage in self.stages:  # what the run owes now (mjxevo.audit: a finished run's audit)
            if stage.due(r.state):
                self._hold(r)
                stage.start(r.state, r.backend)
            stage.poll()
        self.seconds["commit"] += time.perf_counter() - t0
        if r.state.done and self.progress is not None and f.plan is not None:
            self.progress.update(self, force=True)


def device_time_added(sub) -> float:
    """The device seconds a collected submission adds to the stream's: its own, or, launched
    together with others (``sub.joint``, collected in their order), what it ran past the
    longest of those before it, so that rollouts that ran at the same time count their longest."""
    if not sub.joint:
        return sub.device_seconds
    before = sub.joint[: sub.joint.index(sub)]
    return max(0.0, sub.device_seconds - max((o.device_seconds for o in before), default=0.0))


def _names(names: str | list[str], n: int) -> list[str]:
    return [names] * n if isinstance(names, str) else names


def _compiles(backend) -> int:
    return int(getattr(backend, "compiles", 0))


def _distinct(backends: list) -> list:
    """Each backend once, in first-seen order (several runs share one)."""
    return list({id(b): b for b in backends}.values())


# ---- building a stream from run configs: decided and built in `mjxevo.run.backends` ---------------


def make_stream_backends(configs: list[RunConfig], workers: int | None = None, devices: int | None = None,
                         quiet: bool = False, cache_dir: Path | None = None) -> list:
    """The backend of each run, one per set of runs that share rollouts (`run.backends.build_backends`);
    configs left ``auto`` are decided first, for the stream's width."""
    return build_backends(configs, workers, devices, quiet, cache_dir)


def growth_logs(runs: list[StreamRun], quiet: bool = True) -> dict:
    """The growth log of each template backend of ``runs`` (id(backend) -> `GrowthLog`), kept in
    every one of its runs' folders.  A backend whose runs were written before the log (orbax
    checkpoints, no log) starts from their newest checkpoint's template instead."""
    logs = {}
    for backend in _distinct([r.backend for r in runs]):
        sim = getattr(backend, "sim", None)
        if sim is None:
            continue
        mine = [r.state for r in runs if r.backend is backend]
        logs[id(backend)] = log = GrowthLog(sim, [s.checkpoint_dir for s in mine], quiet)
        if not log.records and any(s.committed >= 0 for s in mine):
            saved = [c for c in (s.legacy_checkpoint() for s in mine) if c is not None]
            restore_backend(backend, max(saved, key=lambda c: int(c.get("template_growths", 0)), default=None))
    return logs


def run_stream(entries: list[tuple[RunConfig, Path]], resume: bool = True, workers: int | None = None, quiet: bool = False,
               devices: int | None = None, progress_interval: float | None = None, calibration_dir: Path | None = None) -> list[RunState]:
    """Run (or resume) every run in ``entries`` (config, run folder) in one stream; a
    calibration of the backend is cached in ``calibration_dir`` (a study: its folder)."""
    states: list[RunState] = []
    backends: list = []
    stream_started = time.perf_counter()
    progress = StreamProgress(quiet, PROGRESS_INTERVAL if progress_interval is None else progress_interval)
    progress.start_ticker()
    try:
        progress.setup = "deciding and making the backends"
        resolved, backends = stream_backends([cfg for cfg, _ in entries], [folder for _, folder in entries], calibration_dir, workers,
                                             devices, quiet)
        for cfg, (_, folder) in zip(resolved, entries):
            progress.setup = f"opening runs: {len(states)}/{len(entries)}"
            states.append(RunState(cfg, folder, resume, cfg.backend))
        runs = [StreamRun(s, b) for s, b in zip(states, backends)]
        for r in runs:
            r.state.load(-1)  # every run from the study's first step: its committed generations are replayed (`Stream`)
        writer = Writer()
        run_end = RunEnd(workers, quiet, write=writer.call)  # the audit (mjxevo.audit) and the re-score (mjxevo.rescore)
        stream = Stream(runs, progress, writer, growth_logs=growth_logs(runs, quiet), stages=(run_end,))
        try:
            stream.run()
            for r in runs:  # a run whose last generations were replayed holds its final population again
                Stream._hold(r)
            run_end.close()  # waits for the audits and re-scores of the last runs
        finally:
            writer.close()
            run_end.close_pools()
        if not quiet:
            spent = ", ".join(f"{k} {v:.1f}" for k, v in stream.seconds.items())
            wall = time.perf_counter() - stream_started
            print(f"[stream] {stream.steps:,} steps, {stream.evaluations:,} evaluations in {hms(wall)}; device busy "
                  f"{100 * stream.device_seconds / max(wall, 1e-9):.0f} % ({stream.device_seconds:.1f} s); seconds: {spent}; writer "
                  f"{writer.busy_seconds:.1f} (background); compiles {max(_compiles(b) for b in stream.backends)}",
                  file=sys.stderr, flush=True)  # MJX counts per process
    finally:
        progress.stop()
        for backend in _distinct(backends):
            backend.close()
        for s in states:
            s.db.close()
    return states
