"""The backend interface: what every simulator offers (`Backend`), evaluations in flight
(`Submitted`), the results cut per request (`split_results`), the settings a backend is built
with (`SimSettings`), the backends' names and what this machine offers them.

Which backend a run uses, and which runs share one, is decided in `mjxevo.run.backends`; the
backends themselves are `mjxevo.sim.backends`.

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
- `mjxevo.run.backends.shared_backends` says which runs may share one backend (and so one rollout per step).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from importlib.util import find_spec

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.config import DEFAULT_GPU_DETERMINISM, BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig

BACKENDS = ("auto", "mjx", "warp", "mujoco", "hybrid")
TEMPLATE_BACKENDS = ("mjx", "warp", "hybrid")  # many bodies in one template (`templates.template_host.TemplateHost`; hybrid: its GPU share)
# What `auto` chooses from is measured on this machine at the start of a run or study
# (`mjxevo.sim.calibrate`), not read from a table measured on another one.


def accelerator_present() -> bool:
    import jax  # heavy: loaded only when asked, never in MuJoCo C's worker processes or --help

    return jax.default_backend() in ("gpu", "cuda", "rocm", "tpu")


def warp_installed() -> bool:
    return find_spec("warp") is not None


NO_GPU_REASON = "no GPU/TPU: MuJoCo C on the CPU cores"


def resolve_backend(name: str, batch_size: int = 1) -> tuple[str, str | None]:
    """(backend, reason) where no measurement is needed: a named backend as asked, ``auto``
    without an accelerator MuJoCo C.  ``auto`` on a GPU machine and ``hybrid`` without a
    stored share are decided by a calibration (`mjxevo.sim.calibrate`); here they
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
    # MuJoCo Warp on a GPU: a key of mjxevo.config.GPU_DETERMINISM (MuJoCo C and MJX ignore it).
    gpu_determinism: str = DEFAULT_GPU_DETERMINISM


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
        self.load_seconds = 0.0  # of which: loading the rows onto the device (MuJoCo Warp: set_const included)
        self.joint = None  # the submissions launched together with this one (their device time overlaps), if any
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
