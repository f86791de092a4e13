"""MuJoCo Warp backend: the MJX backend's templates, stepped by MuJoCo Warp in captured graphs.

Bodies are written into the same growing `Template` as for MJX (`TemplateHost`: values
written into the template's compiled model, constants recomputed by MuJoCo C).
MuJoCo Warp (bundled in mujoco-mjx as `mujoco.mjx.third_party.mujoco_warp`) does not vmap a
model: a Model field whose spec starts with ``"*"`` may carry a leading world axis (kernels
read row ``worldid % rows``).  A `_Program` is one template at one number of worlds: its
per-body fields (`per_body_fields`: positions, sizes, masses and everything MuJoCo derives
from them, e.g. geom_aabb, geom_rbound, body_invweight0, dof_invweight0, body_subtreemass,
actuator_acc0) get one row per world, written in place for each new batch of bodies.

An evaluation is three graphs, captured once per program and replayed: reset (MuJoCo Warp's
reset_data + the oscillator phases), one control tick (the SPEC-3 oscillator as a Warp
kernel, then the physics substeps) launched ``control_steps / ticks_per_graph`` times, and
the score (SPEC 6 fitness, fall, non-finite).  On a CUDA device the graphs are CUDA graphs;
on the CPU device Warp records and replays the same launches (much cheaper than launching
each kernel from Python).  Arrays never change shape or address between batches, so a new
batch of bodies is new data: no recompile, no re-capture (`compile_count`).

Contacts live in one pool for all worlds (``naconmax = max_contacts x worlds``) and
constraint rows per world (``njmax``); MuJoCo Warp flags overflows per world, which the
simulator reports (`last_overflow`) instead of dropping contacts silently.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import itertools
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from mjxevo.body.genotype import Body
from mjxevo.sim.template import Template
from mjxevo.sim.template_host import RowField, TemplateHost, distinct, padded_rows
from mjxevo.sim.writer import PARKED_MARGIN
from mjxevo.sim.writer import parked as _parked

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no line per loaded kernel module

import mujoco.mjx.third_party.mujoco_warp as mjw  # noqa: E402  (after the log level)
from mujoco.mjx.third_party.mujoco_warp._src import types as mjw_types  # noqa: E402  (field specs)

# Model fields a body may change.  Of the fields MuJoCo Warp lets carry a world axis, the
# physical ones (visual ones stay shared); only floating-point ones exist per body here.
_PER_BODY_GROUPS = ("qpos", "body_", "jnt_", "dof_", "geom_", "site_", "actuator_")
_VISUAL = ("geom_rgba",)
# Shared fields allowed to differ between bodies of one template (checked by `verify`):
# dof_length only weighs dofs for sleeping, which stays off.
_UNUSED_DIFFERENCES = ("dof_length",)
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
    from warp._src.context import user_modules

    return sum(len(m.execs) for m in list(user_modules.values()))


def _world_fields() -> dict[str, object]:
    """MuJoCo Warp Model fields that may carry a world axis, with their array specs."""
    out = {}
    for f in dataclasses.fields(mjw_types.Model):
        shape = getattr(f.type, "shape", ())
        if shape[:1] == ("*",):
            out[f.name] = f.type
    return out


def per_body_fields(m: mujoco.MjModel) -> tuple[str, ...]:
    """The fields that get one row per world for models of this template."""
    names = []
    for name in _world_fields():
        if not name.startswith(_PER_BODY_GROUPS) or name in _VISUAL:
            continue
        value = getattr(m, name, None)
        if value is not None and np.size(value) and np.issubdtype(np.asarray(value).dtype, np.floating):
            names.append(name)
    return tuple(names)


def body_value(m: mujoco.MjModel, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A per-body field read off the body's MjModel, as MuJoCo Warp lays it out per world."""
    value = np.asarray(getattr(m, name), np.float32)
    if name == "geom_margin":
        # Parked geoms can never touch: MuJoCo Warp's plane and box culls drop every pair
        # whose distance exceeds the summed margins (here -1000 m), before narrowphase.
        value = np.where(_parked(m), np.float32(PARKED_MARGIN), value)
    return value.reshape(shape)


@dataclass(frozen=True)
class _Layout:
    """What every model of one template shares: the MuJoCo reference and per-world shapes."""

    reference: mujoco.MjModel  # the first body's model: structure and shared fields
    fields: tuple[str, ...]
    shapes: dict  # field -> shape of one world's row (vector components included)
    shared: object  # mjw.Model of the reference on the CPU (for `verify`)
    row_fields: list  # how `TemplateHost.body_rows` reads each field


@dataclass(frozen=True, eq=False)
class WarpBatch:
    """One batch of bodies in one template, on the host, ready to be written into a program."""

    template: Template
    rows: dict  # field -> [batch_size, ...] float32, one row per world
    set_slot: np.ndarray  # [B, H] int32
    hinge_active: np.ndarray  # [B, H] float32
    neighbours: np.ndarray  # [B, H, H] int32
    n_bodies: int  # real bodies; the rest of the batch repeats body 0
    token: int  # identifies the batch in a program's cache of what is loaded
    growth: int = 0  # the template (`template_growths`) the rows were written for

    def __len__(self) -> int:
        return len(self.set_slot)

    def with_rows(self, **rows: np.ndarray) -> "WarpBatch":
        """The same bodies with some per-body fields replaced (e.g. actuators switched off)."""
        unknown = set(rows) - set(self.rows)
        if unknown:
            raise ValueError(f"not per-body fields: {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, rows={**self.rows, **rows}, token=next(_TOKENS))


_TOKENS = itertools.count()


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


# ---- one template at one number of worlds ---------------------------------------------------


class _Program:
    """Model, data and captured graphs of one template at ``nworld`` worlds."""

    def __init__(self, layout: _Layout, n_hinges: int, nworld: int, sim: "WarpSimulator", record: bool):
        ref = layout.reference
        if ref.actuator_damping.any():  # MuJoCo Warp folds it into dof_damping: not read per body here
            raise NotImplementedError("actuator damping is not supported by the warp backend")
        self.layout, self.nworld, self.record, self.device = layout, nworld, record, sim.device
        physics, control = sim.physics, sim.control
        self.n_hinges = n_hinges
        self.substeps = physics.substeps(control.control_dt)
        ticks = sim.ticks_per_graph
        if control.control_steps % ticks:
            raise ValueError(f"ticks_per_graph {ticks} must divide the {control.control_steps} control steps")
        self.launches = control.control_steps // ticks
        with wp.ScopedDevice(self.device):
            self.model = mjw.put_model(ref, batch_sizes={f: nworld for f in layout.fields})
            self.model.opt.warn_overflow = 0  # overflows are read from data.overflow, not printed per step
            # Box-box pairs (robot boxes on the hills' ridge boxes) by MuJoCo Warp's box-box
            # primitive, as MuJoCo C collides them, instead of its default GJK/EPA multi-contact:
            # this matches C to 1e-4 m where the default parted by centimetres (docs/design.md).
            self.model.opt.disableflags |= int(mjw.DisableBit.NATIVECCD)
            if sim.broadphase is not None:  # MuJoCo Warp picks NXN (every filtered pair) for models this small
                self.model.opt.broadphase = int(mjw.BroadphaseType[sim.broadphase.upper()])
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
            self.tick = wp.zeros(1, dtype=wp.int32)
            self.fitness = wp.zeros(nworld, dtype=wp.float32)
            self.nonfinite = wp.zeros(nworld, dtype=wp.int32)
            if record:
                self.trajectory = wp.zeros((nworld, control.control_steps, 3), dtype=wp.float32)
                self.contacts = wp.zeros((nworld, control.control_steps), dtype=wp.int32)
        self._control_args = (float(control.control_dt), float(control.frequency_scale), float(sim.body_cfg.geometry.joint_range))
        self._fall_z = float(sim.fitness.fall_z)
        self.loaded: tuple | None = None
        self.graphs = None
        self._build(sim.capture, ticks)

    # The three pieces of an evaluation, as plain launches (captured by _build).
    def _reset(self):
        mjw.reset_data(self.model, self.data, reset=self.every_world)
        wp.launch(_start, dim=(self.nworld, self.phase.shape[1]), inputs=[self.phase, self.bad, self.tick])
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
                wp.launch(_record, dim=(self.nworld, 3), inputs=[d.qpos, self.tick], outputs=[self.trajectory])
                c = d.contact
                wp.launch(_count_contacts, dim=self.naconmax, inputs=[d.nacon, c.dist, c.includemargin, c.worldid, self.tick], outputs=[self.contacts])
                wp.launch(_next_tick, dim=1, inputs=[self.tick])

    def _score(self):
        wp.launch(_score, dim=self.nworld, inputs=[self.data.qpos, self.model.qpos0, self.bad, self._fall_z], outputs=[self.fitness, self.nonfinite])

    def _build(self, capture: bool, ticks: int):
        _COMPILES["count"] += 1
        self._ticks_per_launch = ticks
        with wp.ScopedDevice(self.device):
            # One uncaptured pass loads (compiles) every kernel before anything is captured.
            self._reset()
            self._ticks(1)
            self._score()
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
        with wp.ScopedDevice(self.device):
            for name in self.layout.fields:
                getattr(self.model, name).assign(np.concatenate([b.rows[name] for b in batches]))
            if self.n_hinges:
                self.set_slot.assign(np.concatenate([b.set_slot for b in batches]))
                self.active.assign(np.concatenate([b.hinge_active for b in batches]))
                self.neighbours.assign(np.concatenate([b.neighbours for b in batches]))
        self.loaded = key

    def run(self, learned) -> None:
        """One evaluation of every world (results stay on the device until read)."""
        with wp.ScopedDevice(self.device):
            if isinstance(learned, np.ndarray):
                x = np.zeros(self.learned.shape, np.float32)
                x[:, : learned.shape[1]] = learned
                self.learned.assign(x)
            else:  # a JAX array on the device: handed over through DLPack, no host round trip
                wp.copy(self.learned, wp.from_jax(learned))
            if self.graphs is None:
                self._reset()
                for _ in range(self.launches):
                    self._ticks(self._ticks_per_launch)
                self._score()
            else:
                start, tick, score = self.graphs
                wp.capture_launch(start)
                for _ in range(self.launches):
                    wp.capture_launch(tick)
                wp.capture_launch(score)

    def overflow(self) -> np.ndarray:
        return _host(self.data.overflow) & BUFFER_OVERFLOWS


class WarpSimulator(TemplateHost):
    """The template backend on MuJoCo Warp (see the module docstring).

    ``ticks_per_graph`` control ticks are captured in one graph (1: a graph per tick);
    ``capture=False`` launches every kernel from Python instead, and ``broadphase``
    (``nxn``, ``sap_tile``, ``sap_segmented``) overrides MuJoCo Warp's choice (for measuring).
    """

    def __init__(self, *args, device: str | None = None, ticks_per_graph: int = 1, capture: bool = True, broadphase: str | None = None, **kwargs):
        super().__init__(*args, **kwargs)  # the template parameters: see TemplateHost
        wp.init()
        self.device = wp.get_device(device) if device is not None else wp.get_preferred_device()
        self.ticks_per_graph = ticks_per_graph
        self.capture = capture
        if broadphase is not None and broadphase.upper() not in mjw.BroadphaseType.__members__:
            raise ValueError(f"broadphase {broadphase!r}: allowed {', '.join(n.lower() for n in mjw.BroadphaseType.__members__)}")
        self.broadphase = broadphase
        self._layouts: dict[Template, _Layout] = {}
        self._programs: dict[tuple, _Program] = {}  # least recently used first
        self.max_programs = 4  # device memory: older templates' programs are rebuilt if needed
        self.last_overflow = np.zeros(0, np.int64)  # per world, of the latest rollout
        self.overflowed_bodies = 0  # real bodies (not padding) whose buffers overflowed, all rollouts

    # ---- host side ----------------------------------------------------------------------
    def _make_layout(self, ref: mujoco.MjModel) -> _Layout:
        ref = copy.copy(ref)  # the writer's model changes with every body written into it
        with wp.ScopedDevice("cpu"):
            shared = mjw.put_model(ref)
        fields = per_body_fields(ref)
        shapes = {f: tuple(getattr(shared, f).numpy().shape[1:]) for f in fields}
        row_fields = [RowField(f, f, functools.partial(body_value, name=f, shape=shapes[f]), np.dtype(np.float32), shapes[f],
                               None if f == "geom_margin" else f) for f in fields]
        return _Layout(ref, fields, shapes, shared, row_fields)

    def host_batch(self, bodies: list[Body], terrain=None, verify: bool = False, compiled: bool = False, keys: list[tuple] | None = None) -> WarpBatch:
        """The bodies (repeats allowed; all must fit the template) on ``terrain``, as host rows
        (one world each); ``compiled``: written through MJCF and the compiler (the oracle).

        ``verify`` also compiles each body, builds its own MuJoCo Warp model and checks that
        every field the batch shares equals the template's, and every per-body row equals
        that model's and the written one."""
        if self.template not in self._layouts:
            self._layouts[self.template] = self._make_layout(self.written_model(bodies[0], terrain)[0])
        layout = self._layouts[self.template]
        columns, (set_slot, active, nb) = self.body_rows(bodies, terrain, layout.row_fields, compiled, keys)
        if verify:
            for i, b in enumerate(distinct(bodies)[0]):
                m = self.compiled_model(b, terrain)[0]
                _verify(layout, m, i)
                for f in layout.fields:
                    if not np.allclose(columns[f][i], body_value(m, f, layout.shapes[f]), rtol=1e-5, atol=1e-6):
                        raise RuntimeError(f"body {i}: written field {f} differs from the compiler's")
        return WarpBatch(
            self.template, {f: columns[f] for f in layout.fields},
            set_slot.astype(np.int32), active.astype(np.float32), nb.astype(np.int32),
            n_bodies=len(bodies), token=next(_TOKENS), growth=self.template_growths,
        )

    def device_batch(self, parts: list[WarpBatch], size: int) -> WarpBatch:
        """One batch of ``size`` worlds: the parts' rows in order, padded with the first row
        (the program for ``size`` worlds loads it on its first rollout)."""
        n = self._check_parts(parts, size)
        if any(p.template != self.template for p in parts):
            raise ValueError("host rows were written for an older template; write them again")
        if len(parts) == 1 and n == size:
            return parts[0]
        return WarpBatch(
            self.template, {f: padded_rows([p.rows[f] for p in parts], size) for f in parts[0].rows},
            padded_rows([p.set_slot for p in parts], size), padded_rows([p.hinge_active for p in parts], size),
            padded_rows([p.neighbours for p in parts], size),
            n_bodies=n, token=next(_TOKENS), growth=self.template_growths,
        )

    # ---- device side --------------------------------------------------------------------
    def program(self, template: Template, nworld: int, record: bool = False) -> _Program:
        key = (template, nworld, record)
        program = self._programs.pop(key, None)
        if program is None:
            if len(self._programs) >= self.max_programs:
                del self._programs[next(iter(self._programs))]
            program = _Program(self._layouts[template], template.n_hinges, nworld, self, record)
        self._programs[key] = program
        return program

    concurrent_launches = False  # a program's buffers hold one rollout's results at a time

    def rollout(self, batch: WarpBatch, learned, record: bool = False):
        """learned [batch_size, 5 * max_sets] -> (fitness [B], nonfinite [B]) as NumPy; with
        ``record`` also the core position [B, T, 3] and the active contact count [B, T]
        after each tick."""
        return self.collect(self.launch(batch, learned, record))

    def launch(self, batch: WarpBatch, learned, record: bool = False) -> "_Launched":
        """Start a rollout (on a GPU the graphs run while the host goes on); `collect` waits
        for it.  The next launch of the same program overwrites its results: collect first."""
        program = self.program(batch.template, len(batch.set_slot), record)
        program.load([batch])
        timed = program.device.is_cuda
        start = end = None
        if timed:  # events on the program's stream, around its graphs
            start, end = wp.Event(program.device, enable_timing=True), wp.Event(program.device, enable_timing=True)
            wp.get_stream(program.device).record_event(start)
        t0 = time.perf_counter()
        program.run(learned)
        if timed:
            wp.get_stream(program.device).record_event(end)
        return _Launched(program, batch.n_bodies, record, start, end, None if timed else time.perf_counter() - t0)

    def collect(self, launched: "_Launched"):
        """The results of a `launch` as NumPy (see `rollout`); ``launched.seconds`` then holds
        the device time it took."""
        program = launched.program
        self.last_overflow = program.overflow()
        self.overflowed_bodies += int(np.count_nonzero(self.last_overflow[: launched.n_bodies]))
        out = (_host(program.fitness).astype(float), _host(program.nonfinite).astype(bool))
        if launched.start is not None:
            launched.seconds = wp.get_event_elapsed_time(launched.start, launched.end) / 1e3
        if launched.record:
            return (*out, _host(program.trajectory), _host(program.contacts))
        return out


@dataclass(eq=False)
class _Launched:
    """A rollout in flight: its program, and how its device time is measured (CUDA events
    on a GPU; on Warp's CPU device the launch itself ran it)."""

    program: _Program
    n_bodies: int
    record: bool
    start: object
    end: object
    seconds: float | None


def _host(a: wp.array) -> np.ndarray:
    """A NumPy copy of a result array: one device-to-host copy on a GPU; on the CPU device
    ``numpy()`` is a view of memory the next rollout overwrites, so copy it there."""
    out = a.numpy()
    return out.copy() if a.device.is_cpu else out


def _verify(layout: _Layout, m: mujoco.MjModel, index: int) -> None:
    with wp.ScopedDevice("cpu"):
        own = mjw.put_model(m)
    for f in dataclasses.fields(mjw_types.Model):
        name = f.name
        if name.startswith(("cam_", "light_", "mat_")) or name in _VISUAL + _UNUSED_DIFFERENCES:
            continue
        mine, ref = getattr(own, name), getattr(layout.shared, name)
        if name in layout.fields:
            expected = mine.numpy().reshape(layout.shapes[name])
            if name == "geom_margin":
                expected = np.where(_parked(m), np.float32(PARKED_MARGIN), expected)
            if not np.array_equal(body_value(m, name, layout.shapes[name]), expected):
                raise RuntimeError(f"body {index}: per-body field {name} differs from its own MuJoCo Warp model")
        elif not _same(mine, ref):
            raise RuntimeError(f"body {index}: shared field {name} differs from the template's (it would need a row per body)")


def _same(a, b) -> bool:
    """Equal values of two MuJoCo Warp model fields (arrays, tuples, option structs, scalars)."""
    if isinstance(a, wp.array) or isinstance(b, wp.array):
        return isinstance(a, wp.array) and isinstance(b, wp.array) and a.shape == b.shape and np.array_equal(a.numpy(), b.numpy())
    if isinstance(a, (tuple, list)):
        return isinstance(b, (tuple, list)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b or (a is None and b is None)
