"""MuJoCo Warp on the device: the kernels of an evaluation and the captured graphs that run it.

Owns what runs on the Warp device for the warp backend (mjxevo.sim.backends.warp_backend owns the
host side: which fields a body sets, the rows, the simulator).  A `Program` is one template
at one number of worlds: its MuJoCo Warp model (per-body fields with a world axis) and
data, its buffers, and three graphs captured once and replayed for every batch: reset (MuJoCo
Warp's reset_data + the oscillator phases), one control tick (the SPEC-3 oscillator as a Warp
kernel, then the physics substeps) and the score (SPEC 6 fitness, fall, non-finite).  On a
CUDA device they are CUDA graphs; on the CPU device Warp records and replays the launches.
Arrays never change shape or address between batches, so a new batch is new data: no
recompile, no re-capture (`compile_count`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no line per loaded kernel module

import mujoco.mjx.third_party.mujoco_warp as mjw  # noqa: E402  (after the log level)

from warp._src.context import user_modules  # noqa: E402  (Warp's loaded kernel modules, `module_loads`)

from mjxevo.sim.backends.warp_types import ProgramHost, WarpBatch, _Layout  # noqa: E402

# Overflows of a fixed-size buffer (contacts, constraint rows, ...), not of iteration counts.
BUFFER_OVERFLOWS = int(
    mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE
    | mjw.OverflowType.CCD | mjw.OverflowType.HFIELD | mjw.OverflowType.NVMAX | mjw.OverflowType.EPA_HORIZON
)

_COMPILES = {"count": 0}


def compile_count() -> int:
    """How many programs (= captured graph sets, one per template and world count) were built."""
    return _COMPILES["count"]


def module_loads() -> int:
    """Warp kernel modules loaded (compiled or read from the kernel cache) in this process."""
    return sum(len(m.execs) for m in list(user_modules.values()))


def contact_capacity(physics, n_robot_geoms: int) -> int:
    """Contacts one world may hold: the contact cap, or 4 per robot geom slot without one."""
    return physics.max_contacts if physics.max_contacts > 0 else 4 * n_robot_geoms


# ---- kernels ------------------------------------------------------------------------------


@wp.kernel
def _start(phase: wp.array2d(dtype=wp.float32), bad: wp.array(dtype=wp.int32), tick: wp.array(dtype=wp.int32)):
    w, i = wp.tid()
    phase[w, i] = 0.0
    if i == 0:
        bad[w] = 0
        if w == 0:
            tick[0] = 0


@wp.kernel
def _control(
    learned: wp.array2d(dtype=wp.float32),
    set_slot: wp.array2d(dtype=wp.int32),
    active: wp.array2d(dtype=wp.float32),
    neighbours: wp.array3d(dtype=wp.int32),
    sensordata: wp.array2d(dtype=wp.float32),
    qpos: wp.array2d(dtype=wp.float32),
    dt: wp.float32,
    frequency: wp.float32,
    joint_range: wp.float32,
    phase: wp.array2d(dtype=wp.float32),
    ctrl: wp.array2d(dtype=wp.float32),
    bad: wp.array(dtype=wp.int32),
):
    """mjxevo.control.control_step for hinge i of world w (genes decoded as decode_genes)."""
    w, i = wp.tid()
    n_hinges = set_slot.shape[1]
    touching = sensordata[w, i] > 0.0
    s = wp.where(touching, 1.0, 0.0)
    s_neighbour = float(0.0)
    for j in range(n_hinges):
        if neighbours[w, i, j] != 0 and sensordata[w, j] > 0.0:
            s_neighbour = 1.0
    on = active[w, i]
    base = set_slot[w, i] * 5
    two_pi = 6.283185307179586
    amplitude = learned[w, base + 0] * on
    phase_shift = two_pi * (learned[w, base + 1] * on)
    touch_weight = 4.0 * (learned[w, base + 2] * on) - 4.0
    neighbour_weight = 4.0 * (learned[w, base + 3] * on) - 4.0
    touch_offset = two_pi * (learned[w, base + 4] * on)
    phi = phase[w, i]
    target = amplitude * wp.sin(phi + frequency * phase_shift)
    feedback = wp.sin(phi + touch_offset)
    phase[w, i] = phi + dt * frequency + dt * s * touch_weight * feedback + dt * s_neighbour * neighbour_weight * feedback
    # A non-finite target would be clamped into range by the actuator; flag it like
    # MuJoCo C (bad control) and MJX (NaN state) do.
    if not wp.isfinite(target) or not wp.isfinite(phase[w, i]):
        bad[w] = 1
    ctrl[w, 2 * i] = wp.clamp(target, -joint_range, joint_range) * on
    if i == 0:
        for k in range(qpos.shape[1]):
            if not wp.isfinite(qpos[w, k]):
                bad[w] = 1


@wp.kernel
def _score(
    qpos: wp.array2d(dtype=wp.float32),
    qpos0: wp.array2d(dtype=wp.float32),
    bad: wp.array(dtype=wp.int32),
    fall_z: wp.float32,
    fitness: wp.array(dtype=wp.float32),
    nonfinite: wp.array(dtype=wp.int32),
):
    """SPEC 6: x displacement of the core; 0 when it fell below fall_z or blew up."""
    w = wp.tid()
    blew_up = bad[w] != 0
    for k in range(qpos.shape[1]):
        if not wp.isfinite(qpos[w, k]):
            blew_up = True
    score = qpos[w, 0] - qpos0[w % qpos0.shape[0], 0]
    if blew_up or qpos[w, 2] < fall_z or not wp.isfinite(score):
        score = 0.0
    fitness[w] = score
    nonfinite[w] = wp.where(blew_up, 1, 0)


@wp.kernel
def _record(qpos: wp.array2d(dtype=wp.float32), tick: wp.array(dtype=wp.int32), trajectory: wp.array3d(dtype=wp.float32)):
    w, k = wp.tid()
    t = tick[0]
    if t < trajectory.shape[1]:
        trajectory[w, t, k] = qpos[w, k]


@wp.kernel
def _count_contacts(
    nacon: wp.array(dtype=wp.int32),
    dist: wp.array(dtype=wp.float32),
    includemargin: wp.array(dtype=wp.float32),
    worldid: wp.array(dtype=wp.int32),
    tick: wp.array(dtype=wp.int32),
    counts: wp.array2d(dtype=wp.int32),
):
    """Contacts that generate force (dist below the included margin), per world."""
    c = wp.tid()
    t = tick[0]
    if c < nacon[0] and t < counts.shape[1] and dist[c] < includemargin[c]:
        wp.atomic_add(counts, worldid[c], t, 1)


@wp.kernel
def _next_tick(tick: wp.array(dtype=wp.int32)):
    tick[0] = tick[0] + 1


# ---- the broadphase's pair list, fitted to the bodies a program holds ---------------------------


# A geom is parked in a world where its margin is this low (writer.PARKED_MARGIN, -1000 m): it can
# never be in contact there (MuJoCo Warp's culls drop a pair whose distance exceeds the summed margins).
PARKED_BELOW = -500.0


def live_geoms(margins: np.ndarray) -> np.ndarray:
    """[worlds, ngeom] bool: the geoms not parked in each world (per-world ``geom_margin`` rows)."""
    return np.asarray(margins).reshape(len(margins), -1) > PARKED_BELOW


class PairList:
    """The geom pairs MuJoCo Warp's NXN broadphase tests, cut to the pairs some world of the
    loaded batch can collide.

    MuJoCo Warp tests every pair its filter keeps (contype, parents, welds) in every world:
    ``nworld x pairs`` threads a physics step.  A union template's pairs are mostly pairs of
    geom slots that no one body holds together (parked in every world: a parked geom can never
    be in contact) and the hills' ridges against slots only flat bodies use: 8,224 pairs a
    world for paper.toml's first 900 bodies, of which 3,334 can touch (the NXN kernel was ~15 %
    of such a step on an H100, 2026-12-22, bench/RESULTS.md).  So the program's list holds
    ``capacity`` entries: first, in MuJoCo Warp's order, every pair that both geoms of which are
    live in some world of the batch; then pairs that are not (they emit nothing: the same
    contacts, in the same order).  The list is rewritten in place when a batch is loaded (the
    captured graphs read the same arrays); a batch that needs more than ``capacity`` pairs
    needs a program built for it (`fits`)."""

    COLUMNS = ("nxn_geom_pair_filtered", "nxn_pairid_filtered", "nxn_geom_pair_body")
    SLACK = 0.25  # capacity above the batch's need: the next bodies of a template need a few % more or less
    GROWTH = 1.5  # a program built again for a batch that needs more holds at least this much more than before

    def __init__(self, model, margins: np.ndarray | None, anticipated: np.ndarray | None = None, before: int = 0):
        """``margins``: the geom_margin rows of the first batch (None: keep the whole list);
        ``anticipated``: those of the bodies the template was grown for; ``before``: the
        capacity of the program this one replaces."""
        # The list's parallel arrays, cut and rewritten together: the geom pairs, their pair ids and
        # (MuJoCo Warp 4.2) a body pair per entry, read by its sleep culling (off here, kept consistent).
        self.columns = {name: getattr(model, name).numpy() for name in self.COLUMNS if hasattr(model, name)}
        self.geom_pair = self.columns["nxn_geom_pair_filtered"]
        full = len(self.geom_pair)
        # The batch's need with room, or what the template's growth anticipated (its bodies to come);
        # geometric growth: a program is built again at most a few times, however its bodies change.
        count = lambda rows: int(np.count_nonzero(self.needed(rows)))  # noqa: E731
        needed = None if margins is None else count(margins)
        room = full if needed is None else needed + max(32, int(np.ceil(self.SLACK * needed)))
        anticipated = count(anticipated) if anticipated is not None and len(anticipated) else 0
        self.capacity = min(full, max(room, anticipated, int(self.GROWTH * before)))
        self.written: np.ndarray | None = None  # the entries of the full list in the program's list now
        if self.capacity < full:
            device = model.nxn_geom_pair_filtered.device
            for name, column in self.columns.items():
                setattr(model, name, wp.array(column[: self.capacity], dtype=wp.vec2i, device=device))
            self.written = np.arange(self.capacity)
        self.model = model

    @staticmethod
    def needed_of(geom_pair: np.ndarray, margins: np.ndarray | None) -> np.ndarray:
        """[pairs] bool: the pairs whose two geoms are both live in some world of these rows."""
        if margins is None:
            return np.ones(len(geom_pair), bool)
        live = live_geoms(margins).astype(np.float32)
        together = live.T @ live  # [ngeom, ngeom]: worlds in which both geoms are live
        return together[geom_pair[:, 0], geom_pair[:, 1]] > 0

    def needed(self, margins: np.ndarray | None) -> np.ndarray:
        return self.needed_of(self.geom_pair, margins)

    def fits(self, margins: np.ndarray | None) -> bool:
        return int(np.count_nonzero(self.needed(margins))) <= self.capacity

    def write(self, margins: np.ndarray | None) -> None:
        """The list for a batch with these ``geom_margin`` rows (`fits` must hold)."""
        if self.written is None:  # the whole list: nothing to choose
            return
        need = self.needed(margins)
        chosen = np.flatnonzero(need)
        if len(chosen) > self.capacity:
            raise ValueError(f"the batch needs {len(chosen)} broadphase pairs, the program holds {self.capacity}")
        entries = np.concatenate([chosen, np.flatnonzero(~need)[: self.capacity - len(chosen)]])
        if np.array_equal(entries, self.written):
            return
        for name, column in self.columns.items():
            getattr(self.model, name).assign(column[entries])
        self.written = entries


# ---- one template at one number of worlds ---------------------------------------------------


class Program:
    """Model, data and captured graphs of one template at ``nworld`` worlds."""

    def __init__(self, layout: _Layout, n_hinges: int, nworld: int, sim: ProgramHost, record: bool, margins: np.ndarray | None = None,
                 anticipated_margins: np.ndarray | None = None, pair_capacity_before: int = 0, warm: bool = False):
        """``warm``: only load (compile) every kernel the template's programs run, then stop: no
        graphs, not counted in `compile_count` (`WarpSimulator.warm`)."""
        ref = layout.reference
        if ref.actuator_damping.any():  # MuJoCo Warp folds it into dof_damping: not read per body here
            raise NotImplementedError("actuator damping is not supported by the warp backend")
        self.layout, self.nworld, self.record, self.device = layout, nworld, record, sim.device
        # Its own CUDA stream: the programs of a step's template classes run side by side
        # (`launch_together`), each while-loop of the solver ending with its own worlds.
        self.stream = wp.Stream(self.device) if self.device.is_cuda else None
        physics, control = sim.physics, sim.control
        self.n_hinges = n_hinges
        self.substeps = physics.substeps(control.control_dt)
        ticks = sim.ticks_per_graph
        if control.control_steps % ticks:
            raise ValueError(f"ticks_per_graph {ticks} must divide the {control.control_steps} control steps")
        self.launches = control.control_steps // ticks
        with self.scope():
            self.model = mjw.put_model(ref, batch_sizes={f: nworld for f in layout.fields})
            self.model.opt.warn_overflow = 0  # overflows are read from data.overflow, not printed per step
            self.model.opt.deterministic = sim.determinism_flags  # contacts sorted, canonical rows, ... (GPU_DETERMINISM)
            # Box-box pairs (robot boxes on the hills' ridge boxes) by MuJoCo Warp's box-box
            # primitive, as MuJoCo C collides them, instead of its default GJK/EPA multi-contact:
            # this matches C to 1e-4 m where the default parted by centimetres (docs/design.md).
            self.model.opt.disableflags |= int(mjw.DisableBit.NATIVECCD)
            if sim.broadphase is not None:  # MuJoCo Warp picks NXN (every filtered pair) for models this small
                self.model.opt.broadphase = int(mjw.BroadphaseType[sim.broadphase.upper()])
            # The broadphase's pairs: those the first batch (``margins``: its geom_margin rows) can collide, with
            # room, or those of the bodies the template was grown for (``anticipated_margins``), if more.
            nxn = int(self.model.opt.broadphase) == int(mjw.BroadphaseType.NXN)
            self.pairs = PairList(self.model, margins, anticipated_margins, pair_capacity_before) if nxn else None
            # CUDA graph conditional nodes (the solver's early exit) need CUDA 12.4+.
            self.model.opt.graph_conditional = bool(not wp.get_device().is_cuda or wp.is_conditional_graph_supported())
            robot_geoms = int((ref.geom_bodyid > 0).sum())
            per_world = contact_capacity(physics, robot_geoms)
            rows = int(self.model.nmaxpyramid if ref.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL else self.model.nmaxcondim)
            self.njmax = per_world * rows + ref.njnt + ref.nv + 6 * ref.neq  # contact rows, limits, friction loss, equalities
            self.naconmax = per_world * nworld
            self.data = mjw.make_data(ref, nworld=nworld, naconmax=self.naconmax, njmax=self.njmax)
            h = max(self.n_hinges, 1)
            self.learned = wp.zeros((nworld, sim.max_sets * sim.control.genes_per_set), dtype=wp.float32)
            self.set_slot = wp.zeros((nworld, h), dtype=wp.int32)
            self.active = wp.zeros((nworld, h), dtype=wp.float32)
            self.neighbours = wp.zeros((nworld, h, h), dtype=wp.int32)
            self.phase = wp.zeros((nworld, h), dtype=wp.float32)
            self.bad = wp.zeros(nworld, dtype=wp.int32)
            self.every_world = wp.ones(nworld, dtype=wp.bool)  # reset mask, allocated outside any capture
            self.tick_count = wp.zeros(1, dtype=wp.int32)
            self.fitness = wp.zeros(nworld, dtype=wp.float32)
            self.nonfinite = wp.zeros(nworld, dtype=wp.int32)
            if record:
                self.trajectory = wp.zeros((nworld, control.control_steps, 3), dtype=wp.float32)
                self.contacts = wp.zeros((nworld, control.control_steps), dtype=wp.int32)
        self.derive_on_device = sim.derive_on_device
        self._control_args = (float(control.control_dt), float(control.frequency_scale), float(sim.body_cfg.geometry.joint_range))
        self._fall_z = float(sim.fitness.fall_z)
        self.loaded: tuple | None = None
        self.graphs = None
        self._build(sim.capture, ticks, warm)

    def scope(self):
        """The program's device and stream: every copy, launch and capture of it goes there."""
        # No wait on the device's default stream: a program's work is ordered on its own stream alone.
        return wp.ScopedStream(self.stream, sync_enter=False) if self.stream is not None else wp.ScopedDevice(self.device)

    # The three pieces of an evaluation, as plain launches (captured by _build).
    def _reset(self):
        mjw.reset_data(self.model, self.data, reset=self.every_world)
        wp.launch(_start, dim=(self.nworld, self.phase.shape[1]), inputs=[self.phase, self.bad, self.tick_count])
        if self.record:
            self.contacts.zero_()

    def _ticks(self, n: int):
        m, d = self.model, self.data
        for _ in range(n):
            if self.n_hinges:
                wp.launch(
                    _control, dim=(self.nworld, self.n_hinges),
                    inputs=[self.learned, self.set_slot, self.active, self.neighbours, d.sensordata, d.qpos, *self._control_args],
                    outputs=[self.phase, d.ctrl, self.bad],
                )
            for _ in range(self.substeps):
                mjw.step(m, d)
            if self.record:
                wp.launch(_record, dim=(self.nworld, 3), inputs=[d.qpos, self.tick_count], outputs=[self.trajectory])
                c = d.contact
                wp.launch(_count_contacts, dim=self.naconmax, inputs=[d.nacon, c.dist, c.includemargin, c.worldid, self.tick_count], outputs=[self.contacts])
                wp.launch(_next_tick, dim=1, inputs=[self.tick_count])

    def _score(self):
        wp.launch(_score, dim=self.nworld, inputs=[self.data.qpos, self.model.qpos0, self.bad, self._fall_z], outputs=[self.fitness, self.nonfinite])

    def _build(self, capture: bool, ticks: int, warm: bool = False):
        if not warm:
            _COMPILES["count"] += 1
        self._ticks_per_launch = ticks
        with self.scope():
            # One uncaptured pass loads (compiles) every kernel before anything is captured.
            self._reset()
            self._ticks(1)
            self._score()
            if warm:  # its own work done (not the device's: a rollout may be running beside it), then dropped
                if self.stream is not None:
                    wp.synchronize_stream(self.stream)
                return
            wp.synchronize_device()
            if not capture:
                return
            graphs = []
            for piece in (self._reset, lambda: self._ticks(ticks), self._score):
                with wp.ScopedCapture() as cap:
                    piece()
                graphs.append(cap.graph)
            self.graphs = graphs

    def load(self, batches: list[WarpBatch]) -> None:
        """Write the batches' rows (in order, filling every world) into the program's arrays."""
        key = tuple(b.token for b in batches)
        if key == self.loaded:
            return
        if sum(len(b.set_slot) for b in batches) != self.nworld:
            raise ValueError(f"batches hold {sum(len(b.set_slot) for b in batches)} worlds, the program {self.nworld}")
        with self.scope():
            for name in self.layout.fields:
                getattr(self.model, name).assign(np.concatenate([b.rows[name] for b in batches]))
            if self.pairs is not None:
                self.pairs.write(batch_margins(batches))
            if self.derive_on_device:
                # What mj_setConst would derive from the values just loaded, for every world
                # (subtree masses, body / dof invweight0, actuator_acc0, geom bounds): MuJoCo
                # Warp's own set_const, in float32 (equal to mj_setConst's within 1e-6 relative:
                # tests/sim/test_warp_backend.py).  Every world always, so that a body's model
                # never depends on what else its batch holds.
                mjw.set_const(self.model, self.data)
            if self.n_hinges:
                self.set_slot.assign(np.concatenate([b.set_slot for b in batches]))
                self.active.assign(np.concatenate([b.hinge_active for b in batches]))
                self.neighbours.assign(np.concatenate([b.neighbours for b in batches]))
        self.loaded = key

    def run(self, learned) -> None:
        """One evaluation of every world (results stay on the device until read)."""
        self.begin(learned)
        for _ in range(self.launches):
            self.tick()
        self.finish()

    # `run` in pieces, so that several programs' launches interleave (`launch_together`).
    def begin(self, learned) -> None:
        """The controllers written in, every world reset."""
        with self.scope():
            if isinstance(learned, np.ndarray):
                x = np.zeros(self.learned.shape, np.float32)
                x[:, : learned.shape[1]] = learned
                self.learned.assign(x)
            else:  # a JAX array on the device: handed over through DLPack, no host round trip
                wp.copy(self.learned, wp.from_jax(learned))
            if self.graphs is None:
                self._reset()
            else:
                wp.capture_launch(self.graphs[0], stream=self.stream)

    def tick(self) -> None:
        """``ticks_per_graph`` control ticks (one of the rollout's ``launches``)."""
        if self.graphs is None:
            with self.scope():
                self._ticks(self._ticks_per_launch)
        else:
            wp.capture_launch(self.graphs[1], stream=self.stream)

    def finish(self) -> None:
        """The score of every world."""
        if self.graphs is None:
            with self.scope():
                self._score()
        else:
            wp.capture_launch(self.graphs[2], stream=self.stream)

    def read(self, a: wp.array) -> np.ndarray:
        """A result array on the host, copied on the program's stream (after its rollout)."""
        with self.scope():
            return host_copy(a)

    def overflow(self) -> np.ndarray:
        return self.read(self.data.overflow) & BUFFER_OVERFLOWS


@dataclass(eq=False)
class Launched:
    """A rollout in flight: its program, and how its device time is measured (CUDA events
    on a GPU; on Warp's CPU device the launch itself ran it)."""

    program: Program
    n_bodies: int
    record: bool
    start: object
    end: object
    seconds: float | None
    loading: object = None  # an event before its rows were loaded (`launch_together`)
    load_seconds: float = 0.0  # device time of loading its rows (set_const included), once collected


def batch_margins(batches: list[WarpBatch]) -> np.ndarray | None:
    """The per-world geom_margin rows of batches (None: the margins are not per body)."""
    if any("geom_margin" not in b.rows for b in batches):
        return None
    return np.concatenate([b.rows["geom_margin"] for b in batches])


def host_copy(a: wp.array) -> np.ndarray:
    """A NumPy copy of a result array: one device-to-host copy on a GPU; on the CPU device
    ``numpy()`` is a view of memory the next rollout overwrites, so copy it there."""
    out = a.numpy()
    return out.copy() if a.device.is_cpu else out
