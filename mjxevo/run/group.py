"""The lockstep group: runs of one terrain and learning budget that advance together,
one generation at a time, and share every batched rollout of one backend.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from mjxevo.rescore import at_end  # each finished run's physics audit and re-scored populations, on the backend's MuJoCo C pool
from mjxevo.run.backends import group_backend, restore_backend
from mjxevo.run.config import RunConfig
from mjxevo.run.generation import commit_generation, evaluate_group, evaluations_per_body, plan_generation, row_backends
from mjxevo.run.growths import GrowthLog
from mjxevo.run.progress import Progress
from mjxevo.run.state import RunState


class _Logged:
    """A template backend whose every `prepare` (one per chunk of a generation: where its
    template grows) replays and records the group's growth log at (generation, chunk)."""

    def __init__(self, backend, log: GrowthLog, generation: int):
        self._backend, self._log, self._at = backend, log, (generation, 0)

    def prepare(self, *args, **kwargs):
        self._log.replay(self._at)
        before = self._log.sim.template_growths
        handle = self._backend.prepare(*args, **kwargs)
        self._log.record(self._at, before)
        self._at = (self._at[0], self._at[1] + 1)
        return handle

    def __getattr__(self, name):
        return getattr(self._backend, name)


def step_generation(backend, runs: list[RunState], progress: Progress | None, log: GrowthLog | None = None) -> None:
    """Advance every run (all at the same generation) by one generation and commit it."""
    generation = runs[0].next_generation
    t0 = time.perf_counter()
    compiles0 = backend.compiles
    plans = [plan_generation(run) for run in runs]
    if progress is not None:
        progress.start_generation(generation, sum(len(p.bodies) for p in plans) * evaluations_per_body(runs[0].cfg.learn))
    learner = backend if log is None else _Logged(backend, log, generation)
    outcomes = evaluate_group(learner, runs, plans, None if progress is None else progress.evaluated)
    wall = time.perf_counter() - t0
    n_evals_all = sum(len(o.samples_y) for outs in outcomes for o in outs)
    timing = {"wall_s": wall, "evals_per_s": n_evals_all / max(wall, 1e-9), "compiles": backend.compiles - compiles0}
    names = row_backends(backend, [b for plan in plans for b in plan.bodies], backend.batch_size)
    start = 0
    for run, plan, outs in zip(runs, plans, outcomes):
        n = len(plan.bodies)
        commit_generation(run, plan, outs, names if isinstance(names, str) else names[start : start + n], timing)
        start += n
    if progress is not None:
        best = max(max(m.fitness for m in r.population) for r in runs)
        mean = float(np.mean([np.mean([m.fitness for m in r.population]) for r in runs]))
        progress.update(generation, sum(r.evaluations for r in runs), best, mean, n_evals_all / max(wall, 1e-9),
                        time.perf_counter() - t0, sum(len(p.bodies) for p in plans))


def run_group(runs_cfg: list[RunConfig], out: Path, resume: bool, workers: int | None = None, quiet: bool = False, devices: int | None = None) -> list[RunState]:
    """Run (or resume) several runs that share the same learning budget and terrain."""
    batch_size = runs_cfg[0].evolve.offspring * len(runs_cfg)
    runs_cfg, backend = group_backend(runs_cfg, [out / cfg.name for cfg in runs_cfg], batch_size, out, workers, devices, quiet)
    first = runs_cfg[0]
    runs: list[RunState] = []
    try:
        for cfg in runs_cfg:
            runs.append(RunState(cfg, out / cfg.name, resume, cfg.backend, quiet))
    except BaseException:
        for r in runs:
            r.db.close()
        backend.close()
        raise
    if not quiet:
        for r in runs:
            if r.done:
                print(f"{r.cfg.name}: complete ({r.next_generation} generations); a larger --generations extends it", file=sys.stderr)
            elif r.next_generation > 0:
                print(f"resuming {r.folder} from generation {r.next_generation} (of {r.cfg.generations})", file=sys.stderr)
    log = None
    if getattr(backend, "sim", None) is not None:
        log = GrowthLog(backend.sim, [r.checkpoint_dir for r in runs], quiet)
        if not log.records and any(r.committed >= 0 for r in runs):  # written before the growth log: its checkpoint
            restore_backend(backend, next((c for c in (r.legacy_checkpoint() for r in runs) if c is not None), None))
    label = f"{first.terrain.name} B{first.learn.budget} {len(runs)} run{'s' if len(runs) > 1 else ''}"
    progress = Progress(label, first.generations, quiet, batch_size)
    try:
        while not all(r.done for r in runs):
            g = min(r.next_generation for r in runs if not r.done)
            step_generation(backend, [r for r in runs if r.next_generation == g and not r.done], progress, log)
        at_end(runs, [backend] * len(runs), workers, quiet)
    finally:
        backend.close()
        for r in runs:
            r.db.close()
    return runs
