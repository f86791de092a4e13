"""Simulation backends behind one interface.

- ``mjx``: every body of a batch written into one growing template, one vmapped, jitted
  rollout per batch (GPU/TPU; also runs on CPU, slowly).
- ``warp``: the same templates on MuJoCo Warp, each control tick one captured CUDA graph
  (needs ``warp-lang``: ``pip install -e ".[warp]"``; runs on Warp's CPU device without a GPU).
- ``mujoco``: MuJoCo C, one native MjModel per body, parallel over CPU cores.
- ``auto``: whichever was measured fastest for the batch it will run (`choose_backend`).

All expose ``prepare(bodies) -> handle`` (host work once per batch of bodies) and
``evaluate(handle, learned) -> (fitness, nonfinite)`` where ``learned`` [n_bodies, D_max]
holds one controller vector per body (the learner's flat [0, 1]^(5k) vector, padded).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.cpu import CpuJob, CpuPool

BACKENDS = ("auto", "mjx", "warp", "mujoco")

# What `auto` weighs: 30-s evaluations per second by bodies per BO step on one GPU, and MuJoCo
# C per host core.  PROVISIONAL: raw 20-module hills body, `fast` preset, H200 (issue 11's
# table; MuJoCo C 85.9 on 16 cores).  To be replaced by padded-template figures from
# bench/bench_backends.py (bench/RESULTS.md).  Between measured batches: log-log interpolation.
MEASURED_EVALS30_PER_S: dict[str, dict[int, float]] = {
    "warp": {10: 5.5, 150: 73.3, 900: 373.0, 4096: 943.0},
    "mjx": {10: 1.37, 150: 17.4, 900: 64.5, 4096: 110.0},
}
MUJOCO_EVALS30_PER_S_PER_CORE = 85.9 / 16


def accelerator_present() -> bool:
    import jax

    return jax.default_backend() in ("gpu", "cuda", "rocm", "tpu")


def warp_installed() -> bool:
    from importlib.util import find_spec

    return find_spec("warp") is not None


def _interpolate(table: dict[int, float], batch: int) -> float:
    """Throughput at ``batch`` from measured points: log-log between them; below the smallest
    proportional to the batch (a step costs the same), above the largest flat (saturated)."""
    sizes = sorted(table)
    if batch <= sizes[0]:
        return table[sizes[0]] * batch / sizes[0]
    if batch >= sizes[-1]:
        return table[sizes[-1]]
    xs, ys = np.log(np.array(sizes, float)), np.log(np.array([table[k] for k in sizes], float))
    return float(np.exp(np.interp(np.log(batch), xs, ys)))


def choose_backend(batch_size: int, accelerator: bool, cpu_cores: int, warp: bool,
                   table: dict[str, dict[int, float]] | None = None,
                   mujoco_per_core: float = MUJOCO_EVALS30_PER_S_PER_CORE) -> tuple[str, str]:
    """(backend, one-line reason): the fastest measured for ``batch_size`` bodies per BO step.

    Without an accelerator MuJoCo C wins everywhere (MJX and Warp on a CPU are 10-50x slower
    per step); with one, the GPU backends' measured throughput at this batch is weighed
    against MuJoCo C's on this host's cores."""
    if not accelerator:
        return "mujoco", "no GPU/TPU: MuJoCo C on the CPU cores"
    table = MEASURED_EVALS30_PER_S if table is None else table
    estimate = {"mujoco": mujoco_per_core * cpu_cores}
    for name, points in table.items():
        if name != "warp" or warp:
            estimate[name] = _interpolate(points, batch_size)
    best = max(estimate, key=estimate.get)
    others = ", ".join(f"{n} {v:.0f}" for n, v in sorted(estimate.items(), key=lambda kv: -kv[1]) if n != best)
    missing = "" if warp else "; warp-lang not installed"
    return best, (f"~{estimate[best]:.0f} 30-s evaluations/s measured for {batch_size} bodies per BO step "
                  f"(vs {others}; mujoco on {cpu_cores} cores{missing}; bench/RESULTS.md)")


def resolve_backend(name: str, batch_size: int = 1) -> tuple[str, str | None]:
    """(backend, reason): ``auto`` resolved for this batch size, with why; else as asked."""
    if name not in BACKENDS:
        raise ValueError(f"--backend {name!r}: allowed {', '.join(BACKENDS)}")
    if name == "auto":
        return choose_backend(batch_size, accelerator_present(), len(os.sched_getaffinity(0)), warp_installed())
    return name, None


@dataclass(frozen=True)
class SimSettings:
    body: BodyConfig
    terrain: TerrainConfig
    physics: PhysicsConfig
    control: ControlConfig
    fitness: FitnessConfig


class MujocoBackend:
    name = "mujoco"

    def __init__(self, settings: SimSettings, batch_size: int, workers: int | None = None):
        self.s = settings
        self.batch_size = batch_size
        self.pool = CpuPool(settings.control, settings.fitness, settings.body.geometry.joint_range, workers)

    @property
    def compiles(self) -> int:
        return 0

    def prepare(self, bodies: list[Body], context: list[Body] = ()):
        s = self.s
        return [(b, body_to_mjcf(b, s.body, s.terrain, s.physics, s.fitness.spawn_clearance), b.neighbour_matrix(s.control.neighbour_distance)) for b in bodies]

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        genes_per_set = self.s.control.genes_per_set
        jobs = [CpuJob(xml, hinge_genes(b, learned[i], genes_per_set), nb) for i, (b, xml, nb) in enumerate(handle)]
        return self.pool.map(jobs)

    def close(self) -> None:
        self.pool.close()


class MjxBackend:
    """MJX for every body that fits the template; once the template budget is spent, the
    rare body that does not fit is simulated by MuJoCo C on the host (counted)."""

    name = "mjx"

    def __init__(self, settings: SimSettings, batch_size: int, max_templates: int = 8, workers: int | None = None, devices: int | None = None):
        from mjxevo.sim import sharding
        from mjxevo.sim.mjx_backend import MjxSimulator

        s = settings
        self.s = settings
        # Every device gets an equal share of the batch (padding repeats body 0).
        self.batch_size = sharding.round_up_batch(batch_size, sharding.local_devices(devices))
        self.sim = MjxSimulator(s.body, s.terrain, s.physics, s.control, s.fitness, self.batch_size, max_templates=max_templates, devices=devices)
        self.fallback = MujocoBackend(settings, batch_size, workers)
        self.fallback_bodies = 0

    @property
    def compiles(self) -> int:
        from mjxevo.sim.mjx_backend import compile_count

        return compile_count()

    def prepare(self, bodies: list[Body], context: list[Body] = ()):
        missing = set(self.sim.fit(bodies, list(context)))
        self.fallback_bodies += len(missing)
        on_mjx = [i for i in range(len(bodies)) if i not in missing]
        batch = self.sim.stack([bodies[i] for i in on_mjx]) if on_mjx else None
        on_cpu = sorted(missing)
        cpu = self.fallback.prepare([bodies[i] for i in on_cpu]) if on_cpu else None
        return (batch, on_mjx, cpu, on_cpu)

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        batch, on_mjx, cpu, on_cpu = handle
        fitness = np.zeros(len(on_mjx) + len(on_cpu))
        bad = np.zeros(len(fitness), bool)
        if batch is not None:
            f, nf = self.sim.rollout(batch, _template_rows(learned, on_mjx, self.batch_size))
            _scatter(fitness, bad, on_mjx, f, nf)
        if cpu is not None:
            f, nf = self.fallback.evaluate(cpu, learned[on_cpu])
            fitness[on_cpu], bad[on_cpu] = f, nf
        return fitness, bad

    def close(self) -> None:
        self.fallback.close()


def _template_rows(learned: np.ndarray, rows: list[int], batch_size: int) -> np.ndarray:
    """[batch_size, D] controllers of the bodies simulated in the template (padding: zeros)."""
    x = np.zeros((batch_size, learned.shape[1]), np.float32)
    x[: len(rows)] = learned[rows]
    return x


def _scatter(fitness: np.ndarray, bad: np.ndarray, rows: list[int], f, nf) -> None:
    """Results of a template rollout back into the places of its real bodies."""
    fitness[rows] = np.asarray(f, dtype=float)[: len(rows)]
    bad[rows] = np.asarray(nf)[: len(rows)]


class WarpBackend(MjxBackend):
    """MuJoCo Warp for every body that fits the template (`mjxevo.sim.warp_backend`): the same
    host side, template budget and MuJoCo C fallback as MJX; one device, no sharding."""

    name = "warp"

    def __init__(self, settings: SimSettings, batch_size: int, max_templates: int = 8, workers: int | None = None, device: str | None = None):
        from mjxevo.sim.warp_backend import WarpSimulator

        s = settings
        self.s = settings
        self.batch_size = batch_size
        self.sim = WarpSimulator(s.body, s.terrain, s.physics, s.control, s.fitness, batch_size, max_templates=max_templates, device=device)
        self.fallback = MujocoBackend(settings, batch_size, workers)
        self.fallback_bodies = 0
        self.overflow_evaluations = 0  # body evaluations whose contact/constraint buffers overflowed

    @property
    def compiles(self) -> int:
        from mjxevo.sim.warp_backend import compile_count

        return compile_count()

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.evaluate_many([(handle, learned)])[0]

    def evaluate_many(self, requests: list) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every request's template bodies in one rollout (worlds side by side); the
        fallback bodies on MuJoCo C."""
        on_template = [(h[0], _template_rows(x, h[1], self.batch_size)) for h, x in requests if h[0] is not None]
        rolled = iter(self.sim.rollout_many([b for b, _ in on_template], [x for _, x in on_template]) if on_template else ())
        overflow = iter(np.split(self.sim.last_overflow, len(on_template)) if on_template else ())
        out = []
        for (batch, on_mjx, cpu, on_cpu), learned in requests:
            fitness = np.zeros(len(on_mjx) + len(on_cpu))
            bad = np.zeros(len(fitness), bool)
            if batch is not None:
                _scatter(fitness, bad, on_mjx, *next(rolled))
                self._report_overflow(next(overflow)[: len(on_mjx)])
            if cpu is not None:
                f, nf = self.fallback.evaluate(cpu, learned[on_cpu])
                fitness[on_cpu], bad[on_cpu] = f, nf
            out.append((fitness, bad))
        return out

    def _report_overflow(self, flags: np.ndarray) -> None:
        n = int(np.count_nonzero(flags))
        if n and not self.overflow_evaluations:
            import warnings

            warnings.warn(
                f"warp backend: the contact/constraint buffers overflowed for {n} bodies (MuJoCo Warp flags {sorted(set(int(f) for f in flags if f))}); "
                f"contacts beyond physics.max_contacts = {self.s.physics.max_contacts} per body were dropped. Raise max_contacts.",
                RuntimeWarning, stacklevel=3,
            )
        self.overflow_evaluations += n


def make_backend(name: str, settings: SimSettings, batch_size: int, workers: int | None = None, devices: int | None = None):
    resolved, _ = resolve_backend(name, batch_size)
    if resolved == "mjx":
        return MjxBackend(settings, batch_size, workers=workers, devices=devices)
    if resolved == "warp":
        return WarpBackend(settings, batch_size, workers=workers)
    return MujocoBackend(settings, batch_size, workers)
