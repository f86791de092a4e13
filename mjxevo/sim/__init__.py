"""Simulation backends behind one interface.

- ``mjx``: every body of a batch written into one growing template, one vmapped, jitted
  rollout per batch (GPU/TPU; also runs on CPU, slowly).
- ``warp``: the same templates on MuJoCo Warp, each control tick one captured CUDA graph
  (needs ``warp-lang``: ``pip install -e ".[warp]"``; runs on Warp's CPU device without a GPU).
- ``mujoco``: MuJoCo C, one native MjModel per body, parallel over CPU cores.
- ``hybrid``: each handle's bodies split between MuJoCo Warp and MuJoCo C by a stored share,
  both running at once (`mjxevo.sim.hybrid`).
- ``auto``: whichever this machine measures fastest for the batch it will run: MuJoCo C
  without a GPU, else a short calibration of the run's own bodies (`mjxevo.sim.calibrate`).

The backend contract (`Backend`; a new backend, e.g. MuJoCo Warp, implements it):

- ``name``; ``batch_size``: how many bodies the lockstep path
  (`mjxevo.lifetime.learn_bodies`) puts into one handle; ``compiles``: rollout
  compilations so far (0 if none); ``close()``.
- ``prepare(bodies, context=(), terrain=None) -> handle``: the host work for a list of
  bodies, done once per generation and reused by every BO step of it (MJCF, compiled
  models, template rows).  ``context`` (the current populations) lets a template backend
  grow for the generations ahead; ``terrain`` (default: the settings' one) is the world
  these bodies walk in, so that one backend serves runs on different terrains.  A handle
  stays valid while later handles are prepared (a backend whose structure grows rewrites
  an old handle itself before it next evaluates it).  ``len(handle)`` = its bodies.
- ``evaluate(handle, learned) -> (fitness [n], nonfinite [n])``, ``learned`` [n, D_MAX]:
  one controller vector per body of the handle (the learner's flat [0, 1]^(5k) vector,
  padded to D_MAX = 40).  A body's result depends only on the body, its terrain and its
  vector (and, for a template backend, on the template it is written into), never on the
  other bodies it is evaluated with.
- ``evaluate_many([(handle, learned), ...]) -> [(fitness, nonfinite), ...]``: the
  requests of many handles (of many runs) at once, in as few rollouts as the backend can;
  `mjxevo.stream` calls it once per step with every pending evaluation of a study.  The
  default loops over `evaluate`; MuJoCo C maps every body over one process pool; MJX
  concatenates the handles' template rows into rollouts of a few fixed batch sizes
  (`bucket_sizes`), so compiles stay bounded, and starts them before it runs the MuJoCo C
  fallback bodies, so that both overlap; hybrid submits its C share to the pool and its
  GPU share to the device, and joins the two in order.
- `shared_backends` says which runs may share one backend (and so one rollout per step).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.cpu import CpuJob, CpuPool

BACKENDS = ("auto", "mjx", "warp", "mujoco", "hybrid")
TEMPLATE_BACKENDS = ("mjx", "warp", "hybrid")  # many bodies in one template (`mjx_backend.TemplateHost`; hybrid: its GPU share)
# What `auto` chooses from is measured on this machine at the start of a run or study
# (`mjxevo.sim.calibrate`), not read from a table measured on another one.


def accelerator_present() -> bool:
    import jax

    return jax.default_backend() in ("gpu", "cuda", "rocm", "tpu")


def warp_installed() -> bool:
    from importlib.util import find_spec

    return find_spec("warp") is not None


NO_GPU_REASON = "no GPU/TPU: MuJoCo C on the CPU cores"


def resolve_backend(name: str, batch_size: int = 1) -> tuple[str, str | None]:
    """(backend, reason) where no measurement is needed: a named backend as asked, ``auto``
    without an accelerator MuJoCo C.  ``auto`` on a GPU machine and ``hybrid`` without a
    stored share are decided by a calibration (`mjxevo.sim.calibrate.decide`); here they
    raise."""
    if name not in BACKENDS:
        raise ValueError(f"--backend {name!r}: allowed {', '.join(BACKENDS)}")
    if name == "auto":
        if not accelerator_present():
            return "mujoco", NO_GPU_REASON
        raise ValueError("--backend auto on a GPU machine is decided by a calibration (mjxevo.sim.calibrate.decide)")
    return name, None


@dataclass(frozen=True)
class SimSettings:
    body: BodyConfig
    terrain: TerrainConfig
    physics: PhysicsConfig
    control: ControlConfig
    fitness: FitnessConfig


class Backend:
    """The contract above, with the generic `evaluate_many` (one `evaluate` per request)."""

    name = "backend"
    batch_size: int
    compiles = 0

    def prepare(self, bodies: list[Body], context: list[Body] = (), terrain: TerrainConfig | None = None):
        raise NotImplementedError

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def evaluate_many(self, requests: list[tuple[object, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
        return [self.evaluate(handle, learned) for handle, learned in requests]

    def submit(self, requests: list[tuple[object, np.ndarray]]) -> "Submitted":
        """`evaluate_many`, started: the device (or the pool) works while the caller goes on
        until it asks `Submitted.result()`.  This default evaluates here and now."""
        t0 = time.perf_counter()
        out = self.evaluate_many(requests)
        return Submitted.finished(out, time.perf_counter() - t0, sum(len(h) for h, _ in requests))

    def close(self) -> None:
        pass


class Submitted:
    """Evaluations in flight (`Backend.submit`).  ``result()`` waits for them and returns what
    `evaluate_many` returns; ``device_seconds`` then holds how long the device (or MuJoCo C's
    pool) worked on them; ``evaluated()`` counts the bodies done so far, for progress lines."""

    def __init__(self, finish, bodies: int, evaluated=None):
        self._finish, self.bodies, self._evaluated = finish, bodies, evaluated
        self.device_seconds = 0.0
        self._out = None

    @staticmethod
    def finished(out, seconds: float, bodies: int) -> "Submitted":
        done = Submitted(lambda: out, bodies)
        done.device_seconds = seconds
        return done

    def evaluated(self) -> int:
        if self._out is not None or self._evaluated is None:
            return self.bodies if self._out is not None else 0
        return self._evaluated()

    def result(self):
        if self._out is None:
            self._out = self._finish()
        return self._out


def split_results(fitness: np.ndarray, nonfinite: np.ndarray, sizes: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cut the concatenated results of several requests back into one pair per request."""
    ends = np.cumsum(sizes)
    return [(fitness[e - n : e], nonfinite[e - n : e]) for n, e in zip(sizes, ends)]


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


# The template backends (MJX, MuJoCo Warp) subclass Backend and fall back on MujocoBackend, so
# they are imported here, once both exist, and re-exported: `from mjxevo.sim import MjxBackend`.
from mjxevo.sim.template_backend import MjxBackend, TemplateBackend, WarpBackend, _TemplateHandle, bucket_sizes  # noqa: E402, F401


def make_backend(name: str, settings: SimSettings, batch_size: int, workers: int | None = None, devices: int | None = None,
                 world: TerrainConfig | None = None, gpu_share: float | None = None, handle_sizes: list[int] | None = None):
    """The backend ``name`` (resolved: not auto) for batches of ``batch_size``; ``hybrid``
    needs its ``gpu_share`` (and takes the sizes of one step's handles, `HybridBackend`)."""
    resolved, _ = resolve_backend(name, batch_size)
    if resolved == "hybrid":
        from mjxevo.sim.hybrid import HybridBackend

        if gpu_share is None:
            raise ValueError("--backend hybrid needs a gpu_share (mjxevo.sim.calibrate.decide measures one)")
        if gpu_share > 0 and not warp_installed():
            raise ValueError("--backend hybrid: its GPU share runs on MuJoCo Warp; pip install -e \".[warp]\"")
        return HybridBackend(settings, batch_size, gpu_share, workers=workers, devices=devices, world=world, handle_sizes=handle_sizes)
    if resolved == "mjx":
        return MjxBackend(settings, batch_size, workers=workers, devices=devices, world=world)
    if resolved == "warp":
        return WarpBackend(settings, batch_size, workers=workers, world=world)
    return MujocoBackend(settings, batch_size, workers)


def _world_family(resolved: str, terrain: TerrainConfig):
    """Which terrains one backend can hold: MuJoCo C any (a model per body); a template
    backend (MJX, MuJoCo Warp) one world structure: flat ground, box hills with a given
    ridge count, or one heightfield."""
    from mjxevo.body.terrain import has_ridges, is_flat, ridge_centres

    if resolved not in TEMPLATE_BACKENDS:
        return None
    if is_flat(terrain):
        return "flat"
    return ("ridges", len(ridge_centres(terrain))) if has_ridges(terrain) else ("terrain", terrain)


def shared_backends(resolved: list[str], settings: list[SimSettings]) -> list[tuple[list[int], SimSettings, TerrainConfig | None]]:
    """Partition runs into sets that can share one backend, and so every rollout.

    Runs share when they differ at most in terrain and controller count (a body's learned
    vector is always D_MAX long): MuJoCo C builds each body on its own terrain; MJX puts
    flat runs into the template world of box hills (ridges parked, `MjxSimulator.world`)
    when the study has such hills.  Returns (run indices, settings of the backend, world).
    """
    families: dict[tuple, list[int]] = {}
    for i, (r, s) in enumerate(zip(resolved, settings)):
        common = (r, s.body, s.physics, dataclasses.replace(s.control, n_controllers=1), s.fitness)
        families.setdefault((common, _world_family(r, s.terrain)), []).append(i)

    def ridges(family) -> bool:
        return isinstance(family, tuple) and family[0] == "ridges"

    merged: dict[tuple, list[int]] = {}
    for (common, family), members in families.items():
        if family == "flat":  # flat MJX runs join the first box-hills world of the same settings
            family = next((f for c, f in families if c == common and ridges(f)), family)
        merged.setdefault((common, family), []).extend(members)
    out = []
    for (_, family), members in merged.items():
        members = sorted(members)
        hilly = [i for i in members if _world_family(resolved[i], settings[i].terrain) == family]
        world = settings[hilly[0]].terrain if ridges(family) and len(hilly) < len(members) else None
        out.append((members, settings[hilly[0] if hilly else members[0]], world))
    return sorted(out, key=lambda t: t[0][0])
