"""The template backends: `TemplateBackend`, what MJX (`MjxBackend`) and MuJoCo Warp
(`WarpBackend`) share, with its handles (`_TemplateHandle`) and the rollout sizes it pads a step
to (`bucket_sizes`).

They stand on the contract in `mjxevo.sim.interface` (`Backend`, `Submitted`) and on
`MujocoBackend`, the fallback for the rare body that does not fit a template.  The simulators
themselves are `mjxevo.sim.backends.mjx_backend` (JAX) and `mjxevo.sim.backends.warp_backend`
(Warp), loaded only when a backend of theirs is built.
"""

from __future__ import annotations

import warnings

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.config import TerrainConfig
from mjxevo.sim.backends.cpu import MujocoBackend
from mjxevo.sim.interface import Backend, SimSettings, Submitted


class _TemplateHandle:
    """Bodies prepared for a template backend: template rows (rewritten when the template
    grows) and the rare bodies that did not fit, prepared for the MuJoCo C fallback."""

    def __init__(self, bodies, terrain, on_mjx, host, on_cpu, cpu, keys=None):
        self.bodies, self.terrain = bodies, terrain
        self.keys = keys  # the bodies' morphology keys at prepare (their rows are of these)
        self.on_mjx, self.host = on_mjx, host
        self.on_cpu, self.cpu = on_cpu, cpu
        self.device = None  # the lockstep path's Batch, built on first use

    def __len__(self) -> int:
        return len(self.bodies)


def bucket_sizes(capacity: int, n_devices: int, count: int = 4, largest: int | None = None, between: int = 4) -> tuple[int, ...]:
    """Batch sizes of `MjxBackend.evaluate_many`'s rollouts: ``capacity`` and up to
    ``count - 1`` halvings, each a multiple of the devices, and, where ``largest`` (the
    biggest step the caller will submit: a stream's generation 0, every run's whole initial
    population, each with all its Latin-hypercube rows) exceeds ``capacity``, sizes up to it a
    factor sqrt(2) apart (or, where that takes more than ``between`` sizes, ``between`` sizes
    evenly apart in log), and ``largest`` itself, so that a step of any size goes out as ONE
    rollout padded by at most ~41 % (more with few sizes: MJX, whose sizes each compile):
    above ~1,000 worlds a MuJoCo Warp rollout costs in proportion to its worlds (H200: 12.7 s
    at 4,500 against 5.2 s at 900).  A step is padded up to the smallest size that holds
    it, so compiles stay bounded (at most ``count + between + 1`` per template)."""
    def fit(n: float) -> int:
        return -(-max(1, int(np.ceil(n))) // n_devices) * n_devices

    sizes = {fit(-(-capacity // 2**k)) for k in range(count)}
    if largest is not None and largest > capacity:
        steps = [capacity * 2 ** (k / 2) for k in range(1, 64) if capacity * 2 ** (k / 2) < largest]
        if len(steps) > between:  # more than ``between`` sqrt(2) steps: ``between`` sizes evenly apart in log
            steps = [capacity * (largest / capacity) ** (j / (between + 1)) for j in range(1, between + 1)]
        sizes.update(fit(n) for n in steps)
        sizes.add(fit(largest))
    return tuple(sorted(sizes))


class TemplateBackend(Backend):
    """What MJX and MuJoCo Warp share (`mjxevo.sim.templates.template_host.TemplateHost` on the host):
    every body that fits the template goes into the simulator's rollouts; once the template
    budget is spent, the rare body that does not fit is simulated by MuJoCo C on the host
    (counted).  A subclass makes ``self.sim`` (its simulator) and ``self.buckets``.

    ``world`` (box-built hills): the template carries its ridge boxes in every world, parked
    for flat ones, so runs on flat ground and on these hills share rollouts."""

    def __init__(self, settings: SimSettings, batch_size: int, sim, buckets: tuple[int, ...], workers: int | None = None):
        self.s = settings
        self.batch_size = batch_size
        self.sim = sim
        self.buckets = buckets
        self.fallback = MujocoBackend(settings, batch_size, workers)
        self.fallback_bodies = 0

    def prepare(self, bodies: list[Body], context: list[Body] = (), terrain: TerrainConfig | None = None):
        terrain = self.s.terrain if terrain is None else terrain
        keys = [b.morphology_key() for b in bodies]  # once for fitting and writing
        missing = set(self.sim.fit(bodies, list(context), keys))
        self.fallback_bodies += len(missing)
        on_mjx = [i for i in range(len(bodies)) if i not in missing]
        on_cpu = sorted(missing)
        host = self.sim.host_batch([bodies[i] for i in on_mjx], terrain, keys=[keys[i] for i in on_mjx]) if on_mjx else None
        cpu = self.fallback.prepare([bodies[i] for i in on_cpu], terrain=terrain) if on_cpu else None
        return _TemplateHandle(bodies, terrain, on_mjx, host, on_cpu, cpu, keys)

    def _current(self, handle: _TemplateHandle) -> None:
        """Rewrite the handle's rows if the template grew since they were written."""
        self._refresh([handle])

    def _refresh(self, handles: list[_TemplateHandle]) -> None:
        """`_current` of many handles, in one write per terrain: after a growth every live
        handle is rewritten, and one call over all their bodies saves the writer's per-call
        cost 90 times over (a step's handles hold ~10 bodies each).  The rows are the same as
        handle by handle (each body's are its own)."""
        stale: dict[TerrainConfig, list[_TemplateHandle]] = {}
        seen: set[int] = set()  # a handle may be asked for more than once (its BO candidates)
        for h in handles:
            if h.host is not None and h.host.growth != self.sim.template_growths and id(h) not in seen:
                seen.add(id(h))
                stale.setdefault(h.terrain, []).append(h)
        for terrain, group in stale.items():
            bodies = [h.bodies[i] for h in group for i in h.on_mjx]
            keys = [h.keys[i] for h in group for i in h.on_mjx] if all(h.keys is not None for h in group) else None
            host = self.sim.host_batch(bodies, terrain, keys=keys)
            start = 0
            for h in group:
                h.host = self.sim.host_rows(host, start, start + len(h.on_mjx))
                h.device = None
                start += len(h.on_mjx)

    def evaluate(self, handle: _TemplateHandle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._current(handle)
        fitness = np.zeros(len(handle))
        bad = np.zeros(len(fitness), bool)
        if handle.host is not None:
            if handle.device is None:
                handle.device = self.sim.device_batch([handle.host], self.batch_size)
            n = len(handle.on_mjx)
            x = np.zeros((self.batch_size, learned.shape[1]), np.float32)
            x[:n] = learned[handle.on_mjx]
            f, nf = self.sim.rollout(handle.device, x)
            fitness[handle.on_mjx] = np.asarray(f, dtype=float)[:n]
            bad[handle.on_mjx] = np.asarray(nf)[:n]
        if handle.cpu is not None:
            fitness[handle.on_cpu], bad[handle.on_cpu] = self.fallback.evaluate(handle.cpu, learned[handle.on_cpu])
        return fitness, bad

    def evaluate_many(self, requests):
        return self.submit(requests).result()

    def submit(self, requests):
        """The template rows of all requests in rollouts of the largest bucket (padded up to
        the smallest bucket that holds the last one), started on the device; fallback bodies
        in one background map over the CPU pool while the device runs."""
        return self._launch(requests, self._groups(requests))

    def _launch(self, requests, groups: list[list[int]]) -> Submitted:
        """`submit` of requests already packed into ``groups`` (`_groups`): one rollout after another."""
        before = self._before()
        launched, results = [], []
        for group in groups:
            batch, x = self._rollout_rows(requests, group)
            if launched and not self.sim.concurrent_launches:  # the next launch would overwrite it
                results.append(self.sim.collect(launched[-1][1]))
            launched.append((group, self.sim.launch(batch, x)))  # the device runs while the host goes on
        return self._submitted(requests, launched, results, before)

    def _groups(self, requests) -> list[list[int]]:
        """The requests (indices) packed whole into rollouts of <= buckets[-1] rows, the
        handles' rows rewritten first where the template grew; empty rollouts left out."""
        groups, rows = [[]], 0
        self._refresh([handle for handle, _ in requests])
        for k, (handle, _) in enumerate(requests):
            n = 0 if handle.host is None else len(handle.host)
            if n > self.buckets[-1]:
                raise ValueError(f"a handle of {n} bodies exceeds the largest batch {self.buckets[-1]}")
            if n and rows + n > self.buckets[-1]:
                groups.append([])
                rows = 0
            if n:
                groups[-1].append(k)
                rows += n
        return [g for g in groups if g]

    def _rollout_rows(self, requests, group: list[int]):
        """One rollout's device batch (padded to its bucket) and controller vectors."""
        n = sum(len(requests[k][0].host) for k in group)
        size = next(b for b in self.buckets if b >= n)
        batch = self.sim.device_batch([requests[k][0].host for k in group], size)
        x = np.zeros((size, requests[group[0]][1].shape[1]), np.float32)
        x[:n] = np.concatenate([requests[k][1][requests[k][0].on_mjx] for k in group])
        return batch, x

    def _submitted(self, requests, launched: list, results: list, before) -> Submitted:
        """The fallback bodies started on the CPU pool, and the `Submitted` whose result
        collects the launched rollouts (``results``: those collected already)."""
        cpu = [k for k, (handle, _) in enumerate(requests) if handle.cpu is not None]
        cpu_run = self.fallback.submit([(requests[k][0].cpu, requests[k][1][requests[k][0].on_cpu]) for k in cpu]) if cpu else None

        def finish():
            out = [(np.zeros(len(h)), np.zeros(len(h), bool)) for h, _ in requests]
            collected = results + [self.sim.collect(job) for _, job in launched[len(results):]]
            for (group, job), (f, nf) in zip(launched, collected):
                f, nf = np.asarray(f, dtype=float), np.asarray(nf)
                start = 0
                for k in group:
                    handle = requests[k][0]
                    n = len(handle.on_mjx)
                    out[k][0][handle.on_mjx], out[k][1][handle.on_mjx] = f[start : start + n], nf[start : start + n]
                    start += n
            if cpu_run is not None:
                for k, (f, nf) in zip(cpu, cpu_run.result()):
                    handle = requests[k][0]
                    out[k][0][handle.on_cpu], out[k][1][handle.on_cpu] = f, nf
            device = sum(job.seconds or 0.0 for _, job in launched)
            submitted.load_seconds = sum(getattr(job, "load_seconds", 0.0) for _, job in launched)
            submitted.device_seconds = max(device, cpu_run.device_seconds) if cpu_run is not None else device
            self._finished(before)
            return out

        submitted = Submitted(finish, sum(len(h) for h, _ in requests))
        return submitted

    def _before(self):
        """What `_finished` compares against once a submission's results are in."""
        return None

    def _finished(self, before) -> None:
        pass

    def close(self) -> None:
        self.fallback.close()


def submit_together(pairs: list[tuple[TemplateBackend, list]]) -> list[Submitted]:
    """`TemplateBackend.submit` of several backends' requests, one `Submitted` each, in order.

    Where each backend's requests make one rollout and their simulators run rollouts side by
    side (``launch_many``: MuJoCo Warp, each program on a stream of its own), the rollouts are
    launched together, and the submissions share one ``joint`` list (the stream counts their
    device time once: they ran at the same time).  Otherwise each backend submits in turn: on
    MuJoCo Warp that runs the rollouts one after the other, since the host issues a program's
    graphs tick by tick and waits when CUDA's queue is full (a stream with its flat runs in a
    template of their own measured 6.0-6.3 s a step against 4.1-4.3 s in one template, H100,
    2026-12-25)."""
    launch_many = {getattr(type(b.sim), "launch_many", None) if isinstance(b, TemplateBackend) else None for b, _ in pairs}
    if len(pairs) < 2 or len(launch_many) != 1 or None in launch_many:
        return [b.submit(r) for b, r in pairs]
    groups = [b._groups(r) for b, r in pairs]
    if any(len(g) > 1 for g in groups):
        return [b._launch(r, g) for (b, r), g in zip(pairs, groups)]
    before = [b._before() for b, _ in pairs]
    jobs = [(k, g[0], *b._rollout_rows(r, g[0])) for k, ((b, r), g) in enumerate(zip(pairs, groups)) if g]
    launched = dict(zip([k for k, *_ in jobs], launch_many.pop()([(pairs[k][0].sim, batch, x) for k, _, batch, x in jobs])))
    joint: list[Submitted] = []
    for k, ((b, r), g) in enumerate(zip(pairs, groups)):
        joint.append(b._submitted(r, [(g[0], launched[k])] if g else [], [], before[k]))
        joint[-1].joint = joint
    return joint


class MjxBackend(TemplateBackend):
    """MJX-JAX (`mjxevo.sim.backends.mjx_backend`): the template's rollout vmapped over the batch,
    sharded over ``devices``."""

    name = "mjx"

    def __init__(self, settings: SimSettings, batch_size: int, max_templates: int = 8, workers: int | None = None,
                 devices: int | None = None, world: TerrainConfig | None = None, largest_step: int | None = None):
        # JAX, loaded late on purpose: only an MJX backend needs it (not MuJoCo C's workers, not --help)
        from mjxevo.sim.backends import sharding
        from mjxevo.sim.backends.mjx_backend import MjxSimulator

        s = settings
        # Every device gets an equal share of the batch (padding repeats body 0).
        local = sharding.local_devices(devices)
        batch_size = sharding.round_up_batch(batch_size, local)
        sim = MjxSimulator(s.body, s.terrain, s.physics, s.control, s.fitness, batch_size, max_templates=max_templates,
                           devices=devices, world=world)
        super().__init__(settings, batch_size, sim, bucket_sizes(batch_size, len(local), largest=largest_step), workers)

    @property
    def compiles(self) -> int:
        from mjxevo.sim.backends.mjx_backend import compile_count  # JAX: loaded late on purpose (see __init__)

        return compile_count()


class WarpBackend(TemplateBackend):
    """MuJoCo Warp (`mjxevo.sim.backends.warp_backend`): one device, no sharding.  Contact/constraint
    buffer overflows (MuJoCo Warp flags them per world) are counted and warned about once."""

    name = "warp"

    def __init__(self, settings: SimSettings, batch_size: int, max_templates: int = 8, workers: int | None = None,
                 device: str | None = None, world: TerrainConfig | None = None, largest_step: int | None = None):
        from mjxevo.sim.backends.warp_backend import WarpSimulator  # Warp and MuJoCo Warp, loaded late on purpose: only this backend needs them

        s = settings
        sim = WarpSimulator(s.body, s.terrain, s.physics, s.control, s.fitness, batch_size, max_templates=max_templates,
                            device=device, world=world, determinism=s.gpu_determinism)
        # Up to 8 sizes between the steady width and the largest step: the programs of one template share its
        # kernels, so a size costs a capture (~7-10 s on an H200 for 900 worlds), not a kernel compile.
        super().__init__(settings, batch_size, sim, bucket_sizes(batch_size, 1, largest=largest_step, between=8), workers)

    @property
    def compiles(self) -> int:
        from mjxevo.sim.backends.warp_backend import compile_count  # Warp: loaded late on purpose (see __init__)

        return compile_count()

    @property
    def overflow_evaluations(self) -> int:
        """Body evaluations whose contact/constraint buffers overflowed (padding worlds not counted)."""
        return self.sim.overflowed_bodies

    def evaluate(self, handle, learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        before = self.overflow_evaluations
        out = super().evaluate(handle, learned)
        self._report_overflow(before)
        return out

    def _before(self) -> int:
        return self.overflow_evaluations

    def _finished(self, before: int) -> None:
        self._report_overflow(before)

    def _report_overflow(self, before: int) -> None:
        n = self.overflow_evaluations - before
        if n and not before:
            warnings.warn(
                f"warp backend: the contact/constraint buffers overflowed for {n} bodies (MuJoCo Warp flags "
                f"{sorted(set(int(f) for f in self.sim.last_overflow if f))}); contacts beyond physics.max_contacts = "
                f"{self.s.physics.max_contacts} per body were dropped. Raise max_contacts.",
                RuntimeWarning, stacklevel=3,
            )
