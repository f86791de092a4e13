"""``--backend hybrid``: every step split between a GPU backend and MuJoCo C, both at once.

A GPU machine's host cores sit idle while the GPU runs, and at the batch of a study's tail
(a few hundred bodies) MuJoCo C on 16 cores is faster than the GPU's latency per step
allows (issue 20).  `HybridBackend` puts a fixed share of every handle's bodies on the GPU
backend (MuJoCo Warp; any template backend of the `Backend` contract) and the rest on
MuJoCo C, and runs both at once: `submit` hands the C share to the process pool
(`CpuPool.submit`: the workers simulate while the main thread drives the GPU, the pool's
own threads send the jobs and receive the results), then launches the GPU share; its
``result()`` joins the two in order.

The split never depends on timing.  ``gpu_share`` comes from the calibration
(`mjxevo.sim.calibrate`), is stored with the run (its config's ``gpu_share``) and read back
on resume; a handle of n bodies puts its first `gpu_count` bodies on the GPU, a number that
depends only on the handle's bodies and the share, never on what else is in the step.  So
each body's result is what the backend it ran on gives for it, and the database of a run
is as reproducible as its backends are (MuJoCo C exactly; MuJoCo Warp for a given template,
which the checkpoint holds).
"""

from __future__ import annotations

import hashlib
import math
import os

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.config import TerrainConfig
from mjxevo.sim.backends.cpu import MujocoBackend
from mjxevo.sim.backends.template_backend import MjxBackend, WarpBackend
from mjxevo.sim.interface import Backend, SimSettings, Submitted

GPU_BACKENDS = ("warp", "mjx")


def _dither(bodies: list[Body]) -> float:
    """A number in [0, 1) fixed by the bodies alone (their genotypes)."""
    digest = hashlib.blake2b("\n".join(b.to_json() for b in bodies).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def gpu_count(bodies: list[Body], share: float) -> int:
    """How many of a handle's bodies (its first ones) go to the GPU: floor(share x n + u),
    u in [0, 1) drawn from the bodies' genotypes, so that over many handles the GPU gets
    ``share`` of the bodies on average (not share rounded to 1/n), at most ceil(share x n)."""
    n = len(bodies)
    if share <= 0 or n == 0:
        return 0
    if share >= 1:
        return n
    return min(n, int(math.floor(share * n + _dither(bodies))))


def gpu_capacity(handle_sizes: list[int], share: float) -> int:
    """GPU rows of a step with handles of these sizes, at most (ceil(share x n) each)."""
    return sum(min(n, math.ceil(share * n - 1e-9)) for n in handle_sizes)


def default_cpu_workers() -> int:
    """The hybrid's MuJoCo C workers: every core but one, which drives the GPU (and the study)."""
    return max(1, len(os.sched_getaffinity(0)) - 1)


def hybrid_cpu_workers(workers: int | None = None) -> int:
    """The C share's processes beside a GPU share: ``workers`` (``--workers``, default every
    core but one) but never every core, so the GPU's host thread keeps one: with a C worker
    on each core the GPU's launches wait for a core, and the step for them."""
    return max(1, min(workers or default_cpu_workers(), default_cpu_workers()))


class HybridHandle:
    """A handle's first ``n_gpu`` bodies prepared for the GPU backend, the rest for MuJoCo C."""

    def __init__(self, n: int, n_gpu: int, gpu, cpu):
        self.n, self.n_gpu, self.gpu, self.cpu = n, n_gpu, gpu, cpu

    def __len__(self) -> int:
        return self.n

    def row_backends(self, gpu_name: str) -> list[str]:
        return [gpu_name] * self.n_gpu + ["mujoco"] * (self.n - self.n_gpu)


class HybridBackend(Backend):
    """``gpu_share`` of every handle on ``gpu`` (a template backend), the rest on MuJoCo C
    over ``workers`` processes (`hybrid_cpu_workers`: never every core), both at once.

    ``handle_sizes``: the sizes of one step's handles (a stream: each run's offspring), so
    that the GPU backend's batch holds a step's GPU share in one rollout.  A share of 0 or
    1 makes no backend for the other side."""

    name = "hybrid"

    def __init__(self, settings: SimSettings, batch_size: int, gpu_share: float, gpu: str = "warp", workers: int | None = None,
                 devices: int | None = None, world: TerrainConfig | None = None, handle_sizes: list[int] | None = None,
                 largest_step: int | None = None):
        if not 0 <= gpu_share <= 1:
            raise ValueError(f"gpu_share {gpu_share}: allowed [0, 1]")
        if gpu not in GPU_BACKENDS:
            raise ValueError(f"hybrid GPU backend {gpu!r}: allowed {', '.join(GPU_BACKENDS)}")
        self.s = settings
        self.batch_size = batch_size
        self.share = float(gpu_share)
        self.gpu_name = gpu
        self.cpu_workers = hybrid_cpu_workers(workers)
        self.gpu = self.cpu = None
        if self.share > 0:
            capacity = max(1, gpu_capacity(handle_sizes or [batch_size], self.share))
            # The GPU share of the largest step (a stream's generation 0) in one rollout too, as
            # on the GPU backend alone: each request's share rounds up by less than one body, and
            # that step's requests are chunks of at least the smallest handle.
            largest = None
            if largest_step is not None:
                chunks = math.ceil(largest_step / max(1, min(handle_sizes or [batch_size])))
                largest = min(largest_step, math.ceil(self.share * largest_step) + chunks)
            if gpu == "warp":
                self.gpu = WarpBackend(settings, capacity, workers=self.cpu_workers, world=world, largest_step=largest)
            else:
                self.gpu = MjxBackend(settings, capacity, workers=self.cpu_workers, devices=devices, world=world, largest_step=largest)
        if self.share < 1:
            # Always worker processes (even one): the C share must run beside the main thread.
            self.cpu = MujocoBackend(settings, batch_size, workers if self.share == 0 else self.cpu_workers, processes=self.share > 0)
            self.cpu.pool._ensure()  # started by the main thread: the workers die with it (PR_SET_PDEATHSIG)

    # ---- what the orchestrator reads of a template backend -----------------------------------------
    @property
    def sim(self):
        """The GPU backend's simulator (its template is what a checkpoint holds), or None."""
        return getattr(self.gpu, "sim", None)

    @property
    def compiles(self) -> int:
        return int(getattr(self.gpu, "compiles", 0))

    @property
    def fallback_bodies(self) -> int:
        return int(getattr(self.gpu, "fallback_bodies", 0))

    @property
    def overflow_evaluations(self) -> int:
        return int(getattr(self.gpu, "overflow_evaluations", 0))

    # ---- the contract ------------------------------------------------------------------------------------
    def placement(self, bodies: list[Body]) -> list[str]:
        """The backend each body of a handle of these bodies runs on (what `prepare` does)."""
        k = gpu_count(bodies, self.share)
        return [self.gpu_name] * k + ["mujoco"] * (len(bodies) - k)

    def prepare(self, bodies: list[Body], context: list[Body] = (), terrain: TerrainConfig | None = None) -> HybridHandle:
        k = gpu_count(bodies, self.share)
        gpu = self.gpu.prepare(bodies[:k], context, terrain) if k else None
        cpu = self.cpu.prepare(bodies[k:], terrain=terrain) if k < len(bodies) else None
        return HybridHandle(len(bodies), k, gpu, cpu)

    def evaluate(self, handle: HybridHandle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.evaluate_many([(handle, learned)])[0]

    def evaluate_many(self, requests):
        """The C share started on the pool, the GPU share run meanwhile, both joined in order."""
        return self.submit(requests).result()

    def submit(self, requests) -> Submitted:
        """`evaluate_many`, started: the C share handed to the pool (its workers simulate while
        the main thread goes on), then the GPU share launched on the device; ``result()``
        waits for both and joins them in order.  ``device_seconds``: the longer of the two."""
        cpu = [(h.cpu, x[h.n_gpu : h.n]) for h, x in requests if h.cpu is not None]
        gpu = [(h.gpu, x[: h.n_gpu]) for h, x in requests if h.gpu is not None]
        cpu_run = self.cpu.submit(cpu) if cpu else None
        gpu_run = self.gpu.submit(gpu) if gpu else None
        runs = [r for r in (gpu_run, cpu_run) if r is not None]

        def finish():
            gpu_out = iter(gpu_run.result() if gpu_run is not None else [])
            cpu_out = iter(cpu_run.result() if cpu_run is not None else [])
            out = []
            for h, _ in requests:
                parts = ([next(gpu_out)] if h.gpu is not None else []) + ([next(cpu_out)] if h.cpu is not None else [])
                out.append((np.concatenate([np.asarray(f, dtype=float) for f, _ in parts]),
                            np.concatenate([np.asarray(b, dtype=bool) for _, b in parts])))
            submitted.device_seconds = max((r.device_seconds for r in runs), default=0.0)
            return out

        submitted = Submitted(finish, sum(len(h) for h, _ in requests), lambda: sum(r.evaluated() for r in runs))
        return submitted

    def close(self) -> None:
        for b in (self.gpu, self.cpu):
            if b is not None:
                b.close()
