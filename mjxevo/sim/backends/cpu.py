"""MuJoCo C backend: each body compiled to its own MjModel and simulated natively.

On machines without an accelerator MJX is 10-50x slower per step than MuJoCo C for
robots this small (MJX-NOTES), so the CPU path does not pad or batch: every body gets
the MjModel of its own MJCF and evaluations are spread over worker processes.  The
controller is the same `mjxevo.control.control_step` the MJX path traces, run with NumPy.

This module deliberately imports no JAX: worker processes start fast and stay small.
"""

from __future__ import annotations

import ctypes
import hashlib
import multiprocessing as mp
from multiprocessing import resource_tracker
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import mujoco
import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import ControlConfig, FitnessConfig, TerrainConfig
from mjxevo.control import control_step, decode_genes, hinge_genes
from mjxevo.sim.interface import Backend, SimSettings, Submitted, split_results


@dataclass(frozen=True)
class CpuJob:
    xml: str
    genes: np.ndarray  # [h, 5] per-hinge genes
    neighbours: np.ndarray  # [h, h] bool


@dataclass(frozen=True)
class RolloutResult:
    fitness: float
    nonfinite: bool
    fell: bool
    trajectory: np.ndarray | None = None  # [control_steps + 1, 3] core positions


# Compiled models per worker, least recently used evicted first.  Bounded (a model is
# ~60-100 KB, so <= ~100 MB per worker) but above the bodies of one step of the paper's
# study in one stream (900, which every worker sees, since jobs go to whichever is free):
# a smaller cache, or one cleared when full, recompiles every model every step.
MODEL_CACHE_SIZE = 1024
_MODEL_CACHE: OrderedDict[str, mujoco.MjModel] = OrderedDict()


def compiled_model(xml: str) -> mujoco.MjModel:
    key = hashlib.sha1(xml.encode()).hexdigest()
    model = _MODEL_CACHE.get(key)
    if model is None:
        model = _MODEL_CACHE[key] = mujoco.MjModel.from_xml_string(xml)
        while len(_MODEL_CACHE) > MODEL_CACHE_SIZE:
            _MODEL_CACHE.popitem(last=False)
    else:
        _MODEL_CACHE.move_to_end(key)
    return model


def score(start_x: float, end: np.ndarray, nonfinite: bool, fitness_cfg: FitnessConfig) -> tuple[float, bool]:
    """SPEC 6: x displacement of the core; 0 when it fell below fall_z or blew up."""
    fell = bool(np.isfinite(end).all() and end[2] < fitness_cfg.fall_z)
    if nonfinite or fell:
        return 0.0, fell
    return float(end[0] - start_x), fell


def rollout(
    job: CpuJob,
    control: ControlConfig,
    fitness_cfg: FitnessConfig,
    joint_range: float,
    record: bool = False,
    model: mujoco.MjModel | None = None,
    observer=None,
) -> RolloutResult:
    """One closed-loop rollout. ``observer(tick, data)`` (optional) sees the state before
    the first control tick (tick -1) and after every tick (e.g. to render frames)."""
    m = model if model is not None else compiled_model(job.xml)
    d = mujoco.MjData(m)
    if observer is not None:
        mujoco.mj_forward(m, d)
        observer(-1, d)
    n_hinges = len(job.genes)
    substeps = int(round(control.control_dt / m.opt.timestep))
    params = decode_genes(np.asarray(job.genes, dtype=float))
    neighbours = np.asarray(job.neighbours, dtype=bool).reshape(n_hinges, n_hinges)
    phase = np.zeros(n_hinges)
    start_x = float(d.qpos[0])
    traj = [d.qpos[:3].copy()] if record else None
    nonfinite = False
    for tick in range(control.control_steps):
        touch = d.sensordata[:n_hinges]
        target, phase = control_step(phase, touch, params, neighbours, control, joint_range, np)
        d.ctrl[0::2] = target
        mujoco.mj_step(m, d, substeps)
        # MuJoCo C silently resets the state when accelerations blow up (and zeroes a
        # non-finite control): both count as non-finite, as NaN does in MJX.
        if _blew_up(d):
            nonfinite = True
            break
        if record:
            traj.append(d.qpos[:3].copy())
        if observer is not None:
            observer(tick, d)
    fitness, fell = score(start_x, d.qpos[:3].copy(), nonfinite, fitness_cfg)
    return RolloutResult(fitness, nonfinite, fell, np.array(traj) if record else None)


def _blew_up(d: mujoco.MjData) -> bool:
    w = d.warning
    return bool(w[mujoco.mjtWarning.mjWARN_BADQACC].number or w[mujoco.mjtWarning.mjWARN_BADCTRL].number
                or w[mujoco.mjtWarning.mjWARN_BADQPOS].number or w[mujoco.mjtWarning.mjWARN_BADQVEL].number
                or not np.isfinite(d.qpos).all())


# ---- parallel evaluation -------------------------------------------------------------------

_WORKER_SETTINGS: tuple | None = None
_PARENT_PID: int | None = None


def _init_worker(settings: tuple, parent_pid: int | None = None, die_with_parent: bool = False) -> None:
    """Worker set-up.  A worker must end quietly when its parent ends: after a kill -9 of the
    main process a worker that was mid-rollout would otherwise fail to send its result and
    print a BrokenPipeError traceback.  On Linux the kernel kills it with its parent
    (PR_SET_PDEATHSIG; only when the pool was made by the main thread, since the signal
    follows the creating thread); elsewhere each job checks the parent before answering."""
    global _WORKER_SETTINGS, _PARENT_PID
    _WORKER_SETTINGS, _PARENT_PID = settings, parent_pid
    if parent_pid is None:
        return
    if die_with_parent and sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    _exit_if_orphaned()


def _exit_if_orphaned() -> None:
    if _PARENT_PID is not None and os.getppid() != _PARENT_PID:
        os._exit(0)


def _run_job(job: CpuJob) -> tuple[float, bool]:
    control, fitness_cfg, joint_range = _WORKER_SETTINGS
    r = rollout(job, control, fitness_cfg, joint_range)
    _exit_if_orphaned()  # nobody left to answer
    return r.fitness, r.nonfinite


def _quiet_resource_tracker() -> None:
    """Start multiprocessing's resource tracker without its leaked-semaphore warning.

    After a kill -9 of the main process the tracker unlinks the pool's semaphores (what it
    is for) and warns that it did, on the user's terminal; the cleanup is kept, the warning
    is not (the tracker takes its warning filters from sys.warnoptions when it starts)."""
    option = "ignore:resource_tracker:UserWarning"
    added = option not in sys.warnoptions
    if added:
        sys.warnoptions.append(option)
    try:
        resource_tracker.ensure_running()
    finally:
        if added:
            sys.warnoptions.remove(option)


class CpuPool:
    """Evaluates CpuJobs over worker processes (``spawn``: safe next to a JAX parent).

    With one worker the jobs run in the calling process, unless ``processes`` (a pool that
    works beside the caller, as `submit` needs for the hybrid backend's CPU share)."""

    def __init__(self, control: ControlConfig, fitness_cfg: FitnessConfig, joint_range: float, workers: int | None = None,
                 processes: bool = False):
        self.settings = (control, fitness_cfg, joint_range)
        self.workers = workers or max(1, len(os.sched_getaffinity(0)))
        self.processes = processes
        self._pool = None

    def _ensure(self):
        if self._pool is None and (self.workers > 1 or self.processes):
            ctx = mp.get_context("spawn")
            _quiet_resource_tracker()
            main_thread = threading.current_thread() is threading.main_thread()
            self._pool = ctx.Pool(self.workers, initializer=_init_worker, initargs=(self.settings, os.getpid(), main_thread))
        return self._pool

    def map(self, jobs: list[CpuJob]) -> tuple[np.ndarray, np.ndarray]:
        if not jobs:
            return np.zeros(0), np.zeros(0, dtype=bool)
        pool = self._ensure()
        if pool is None:
            _init_worker(self.settings)
            out = [_run_job(j) for j in jobs]
        else:
            chunk = max(1, len(jobs) // (4 * self.workers))
            out = pool.map(_run_job, jobs, chunksize=chunk)
        fitness = np.array([o[0] for o in out], dtype=float)
        nonfinite = np.array([o[1] for o in out], dtype=bool)
        return fitness, nonfinite

    def submit(self, jobs: list[CpuJob]) -> "PoolRun":
        """`map` in the background: the workers run while the caller goes on (without worker
        processes, the jobs run here and now).  ``PoolRun.result()`` waits for them."""
        return PoolRun(self, jobs)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PoolRun:
    """Jobs in flight on a `CpuPool`: ``evaluated`` counts those done, ``seconds`` is the time
    from submission to the last one, ``result()`` waits and returns (fitness, nonfinite)."""

    def __init__(self, pool: CpuPool, jobs: list[CpuJob]):
        self.evaluated, self.seconds = 0, 0.0
        self._out: list = [None] * len(jobs)
        self._error: BaseException | None = None
        t0 = time.perf_counter()
        workers = pool._ensure() if jobs else None
        if workers is None:  # no worker processes: here and now
            if jobs:
                _init_worker(pool.settings)
            for i, job in enumerate(jobs):
                self._out[i] = _run_job(job)
                self.evaluated += 1
            self.seconds, self._thread = time.perf_counter() - t0, None
            return
        chunk = max(1, len(jobs) // (4 * pool.workers))

        def consume():
            try:
                for i, out in enumerate(workers.imap(_run_job, jobs, chunksize=chunk)):
                    self._out[i] = out
                    self.evaluated += 1
            except BaseException as e:  # re-raised by result(), in the caller's thread
                self._error = e
            self.seconds = time.perf_counter() - t0

        self._thread = threading.Thread(target=consume, name="mujoco-pool", daemon=True)
        self._thread.start()

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if self._thread is not None:
            self._thread.join()
        if self._error is not None:
            raise self._error
        return (np.array([o[0] for o in self._out], dtype=float).reshape(-1),
                np.array([o[1] for o in self._out], dtype=bool).reshape(-1))


class MujocoBackend(Backend):
    name = "mujoco"

    def __init__(self, settings: SimSettings, batch_size: int, workers: int | None = None, processes: bool = False):
        self.s = settings
        self.batch_size = batch_size
        self.pool = CpuPool(settings.control, settings.fitness, settings.body.geometry.joint_range, workers, processes)

    def prepare(self, bodies: list[Body], context: list[Body] = (), terrain: TerrainConfig | None = None):
        s = self.s
        terrain = s.terrain if terrain is None else terrain
        return [(b, body_to_mjcf(b, s.body, terrain, s.physics, s.fitness.spawn_clearance), b.neighbour_matrix(s.control.neighbour_distance)) for b in bodies]

    def _jobs(self, handle, learned: np.ndarray) -> list[CpuJob]:
        genes_per_set = self.s.control.genes_per_set
        return [CpuJob(xml, hinge_genes(b, learned[i], genes_per_set), nb) for i, (b, xml, nb) in enumerate(handle)]

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.pool.map(self._jobs(handle, learned))

    def evaluate_many(self, requests):
        """Every body of every request in one map over the pool (load-balanced)."""
        return self.submit(requests).result()

    def submit(self, requests):
        jobs = [job for handle, learned in requests for job in self._jobs(handle, learned)]
        run = self.pool.submit(jobs)
        sizes = [len(handle) for handle, _ in requests]

        def finish():
            out = split_results(*run.result(), sizes)
            submitted.device_seconds = run.seconds
            return out

        submitted = Submitted(finish, len(jobs), lambda: run.evaluated)
        return submitted

    def close(self) -> None:
        self.pool.close()
