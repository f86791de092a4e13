"""Simulation backends behind one interface.

- ``mjx``: every body of a batch written into one growing template, one vmapped, jitted
  rollout per batch (GPU/TPU; also runs on CPU, slowly).
- ``mujoco``: MuJoCo C, one native MjModel per body, parallel over CPU cores.
- ``auto``: ``mjx`` when JAX sees a GPU or TPU, else ``mujoco``.

Both expose ``prepare(bodies) -> handle`` (host work once per batch of bodies) and
``evaluate(handle, learned) -> (fitness, nonfinite)`` where ``learned`` [n_bodies, D_max]
holds one controller vector per body (the learner's flat [0, 1]^(5k) vector, padded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.cpu import CpuJob, CpuPool

BACKENDS = ("auto", "mjx", "mujoco")


def accelerator_present() -> bool:
    import jax

    return jax.default_backend() in ("gpu", "cuda", "rocm", "tpu")


def resolve_backend(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"--backend {name!r}: allowed {', '.join(BACKENDS)}")
    if name == "auto":
        return "mjx" if accelerator_present() else "mujoco"
    return name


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
            x = np.zeros((self.batch_size, learned.shape[1]), np.float32)
            x[: len(on_mjx)] = learned[on_mjx]
            f, nf = self.sim.rollout(batch, x)
            fitness[on_mjx] = np.asarray(f, dtype=float)[: len(on_mjx)]
            bad[on_mjx] = np.asarray(nf)[: len(on_mjx)]
        if cpu is not None:
            f, nf = self.fallback.evaluate(cpu, learned[on_cpu])
            fitness[on_cpu], bad[on_cpu] = f, nf
        return fitness, bad

    def close(self) -> None:
        self.fallback.close()


def make_backend(name: str, settings: SimSettings, batch_size: int, workers: int | None = None, devices: int | None = None):
    resolved = resolve_backend(name)
    if resolved == "mjx":
        return MjxBackend(settings, batch_size, workers=workers, devices=devices)
    return MujocoBackend(settings, batch_size, workers)
