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

    def prepare(self, bodies: list[Body]):
        s = self.s
        return [(b, body_to_mjcf(b, s.body, s.terrain, s.physics, s.fitness.spawn_clearance), b.neighbour_matrix(s.control.neighbour_distance)) for b in bodies]

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        genes_per_set = self.s.control.genes_per_set
        jobs = [CpuJob(xml, hinge_genes(b, learned[i], genes_per_set), nb) for i, (b, xml, nb) in enumerate(handle)]
        return self.pool.map(jobs)

    def close(self) -> None:
        self.pool.close()


class MjxBackend:
    name = "mjx"

    def __init__(self, settings: SimSettings, batch_size: int, max_sets: int = 8):
        from mjxevo.sim.mjx_backend import MjxSimulator

        s = settings
        self.s = settings
        self.batch_size = batch_size
        self.sim = MjxSimulator(s.body, s.terrain, s.physics, s.control, s.fitness, batch_size, max_sets)

    @property
    def compiles(self) -> int:
        from mjxevo.sim.mjx_backend import compile_count

        return compile_count()

    def prepare(self, bodies: list[Body]):
        return self.sim.stack(bodies)

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = handle.n_bodies
        x = np.zeros((self.batch_size, learned.shape[1]), np.float32)
        x[:n] = learned[:n]
        f, bad = self.sim.rollout(handle, x)
        return np.asarray(f, dtype=float)[:n], np.asarray(bad)[:n]

    def close(self) -> None:
        pass


def make_backend(name: str, settings: SimSettings, batch_size: int, workers: int | None = None):
    resolved = resolve_backend(name)
    if resolved == "mjx":
        return MjxBackend(settings, batch_size)
    return MujocoBackend(settings, batch_size, workers)
