"""MuJoCo Warp backend, the host side: the template's bodies as rows of per-world fields.

Bodies are written into the same growing `Template` as for MJX (`TemplateHost`: values
written into the template's compiled model, constants recomputed by MuJoCo C).
MuJoCo Warp (bundled in mujoco-mjx as `mujoco.mjx.third_party.mujoco_warp`) does not vmap a
model: a Model field whose spec starts with ``"*"`` may carry a leading world axis (kernels
read row ``worldid % rows``).  Per template, its per-body fields (`per_body_fields`:
positions, sizes, masses and everything MuJoCo derives from them, e.g. geom_aabb,
geom_rbound, body_invweight0, dof_invweight0, body_subtreemass, actuator_acc0) get one row
per world; `WarpSimulator` writes them for each new batch of bodies into a
`warp_program.Program` (the device side: kernels and captured graphs, one per template and
number of worlds), launches it and collects the results.

Contacts live in one pool for all worlds (``naconmax = max_contacts x worlds``) and
constraint rows per world (``njmax``); MuJoCo Warp flags overflows per world, which the
simulator reports (`last_overflow`) instead of dropping contacts silently.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import operator
import time

import mujoco
import numpy as np
import warp as wp

from mjxevo import killpoints
from mjxevo.body.genotype import Body
from mjxevo.config import DEFAULT_GPU_DETERMINISM, GPU_DETERMINISM
from mjxevo.sim.templates.template import Template
from mjxevo.sim.templates.template_host import RowField, TemplateHost, distinct, padded_rows
from mjxevo.sim.templates.writer import PARKED_MARGIN
from mjxevo.sim.templates.writer import DERIVED_FIELDS
from mjxevo.sim.templates.writer import parked as _parked
from mjxevo.sim.backends.warp_types import _TOKENS, WarpBatch, _Layout  # noqa: F401  (WarpBatch re-exported)
from mjxevo.sim.backends.warp_program import BUFFER_OVERFLOWS, Launched, Program, batch_margins, compile_count, contact_capacity, host_copy, module_loads  # noqa: F401  (re-exported)

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no line per loaded kernel module

import mujoco.mjx.third_party.mujoco_warp as mjw  # noqa: E402  (after the log level)
from mujoco.mjx.third_party.mujoco_warp._src import types as mjw_types  # noqa: E402  (field specs)

# Model fields a body may change.  Of the fields MuJoCo Warp lets carry a world axis, the
# physical ones (visual ones stay shared); only floating-point ones exist per body here.
_PER_BODY_GROUPS = ("qpos", "body_", "jnt_", "dof_", "geom_", "site_", "actuator_")
_VISUAL = ("geom_rgba",)
# Shared fields allowed to differ between bodies of one template (checked by `verify`):
# dof_length only weighs dofs for sleeping, which stays off; the static bounding-volume tree
# (bvh_*, new in MuJoCo Warp 4.2) is read only by the flex, SDF and IPC collision kernels, and
# these models hold no flex and no SDF geom.
_UNUSED_DIFFERENCES = ("dof_length", "bvh_nodeid", "bvh_aabb")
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
        if not name.startswith(_PER_BODY_GROUPS) or name in _VISUAL + _UNUSED_DIFFERENCES:
            continue  # (MuJoCo Warp 4.2 gives dof_length a world axis; unused here, it stays the template's)
        value = getattr(m, name, None)
        if value is not None and np.size(value) and np.issubdtype(np.asarray(value).dtype, np.floating):
            names.append(name)
    return tuple(names)


def _rows_value(rows, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """`body_value` of n bodies at once, off `writer.BodyValues`: [n, *shape]."""
    return body_value(rows, name, (rows.n,) + shape)


def body_value(m: mujoco.MjModel, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A per-body field read off the body's MjModel, as MuJoCo Warp lays it out per world."""
    value = np.asarray(getattr(m, name), np.float32)
    if name == "geom_margin":
        # Parked geoms can never touch: MuJoCo Warp's plane and box culls drop every pair
        # whose distance exceeds the summed margins (here -1000 m), before narrowphase.
        value = np.where(_parked(m), np.float32(PARKED_MARGIN), value)
    return value.reshape(shape)


# A per-body field's element shape in MuJoCo Warp's layout (its row's shape after the model
# dimension, e.g. geom_aabb: (2, 3) against MuJoCo's 6), learnt from the first template's
# MuJoCo Warp model: a later template (a growth) needs no conversion of its own (~0.1-0.2 s).
_ELEMENT_SHAPES: dict[str, tuple[int, ...]] = {}


TICKS_PER_GRAPH = 1  # control ticks captured in one graph, at most (20: a 30-s rollout in 30 launches; the same device time, bench_classes --ticks)


class WarpSimulator(TemplateHost):
    """The template backend on MuJoCo Warp (see the module docstring).

    ``ticks_per_graph`` control ticks are captured in one graph (default: the largest
    divisor of the control ticks up to `TICKS_PER_GRAPH`, so that a 30-s rollout is ~30
    graph launches: the host's launches never fill CUDA's launch queue and block it, so
    that it goes on, and other programs' launches go out, while the device runs);
    ``capture=False`` launches every kernel from Python instead, ``broadphase``
    (``nxn``, ``sap_tile``, ``sap_segmented``) overrides MuJoCo Warp's choice and
    ``cut_pairs=False`` keeps its whole NXN pair list (both for measuring); ``determinism``:
    a key of mjxevo.config.GPU_DETERMINISM.
    """

    def __init__(self, *args, device: str | None = None, ticks_per_graph: int | None = None, capture: bool = True, broadphase: str | None = None,
                 derive_on_device: bool | None = None, cut_pairs: bool = True, determinism: str = DEFAULT_GPU_DETERMINISM, **kwargs):
        super().__init__(*args, **kwargs)  # the template parameters: see TemplateHost
        wp.init()
        self.device = wp.get_device(device) if device is not None else wp.get_preferred_device()
        # What mj_setConst derives from a body's values (subtree masses, invweight0,
        # actuator_acc0, geom bounds): on a GPU, MuJoCo Warp's own `set_const` computes it on
        # the device for every world at once when a batch is loaded (warp_program.Program.load)
        # and the host writes the values only (0.3-0.9 ms a body less of `prepare` on the
        # host, issue 19).  On Warp's CPU device that kernel is slower than the host's
        # mj_setConst (4.4 s for 900 worlds against ~0.3 s: bench/RESULTS.md), so there the
        # host derives them, as the MJX backend does.  None: by the device.
        self.derive_on_device = self.device.is_cuda if derive_on_device is None else derive_on_device
        steps = self.control.control_steps
        self.ticks_per_graph = ticks_per_graph or max(k for k in range(1, min(TICKS_PER_GRAPH, steps) + 1) if steps % k == 0)
        self.capture = capture
        if broadphase is not None and broadphase.upper() not in mjw.BroadphaseType.__members__:
            raise ValueError(f"broadphase {broadphase!r}: allowed {', '.join(n.lower() for n in mjw.BroadphaseType.__members__)}")
        self.broadphase = broadphase
        # The NXN broadphase's pair list cut to the pairs a batch can collide (`warp_program.PairList`);
        # False: every pair MuJoCo Warp's filter keeps (for measuring).
        self.cut_pairs = cut_pairs
        # MuJoCo Warp's opt.deterministic for every program (mjxevo.config.GPU_DETERMINISM names the flags).
        if determinism not in GPU_DETERMINISM:
            raise ValueError(f"gpu_determinism {determinism!r}: allowed {', '.join(GPU_DETERMINISM)}")
        self.determinism = determinism
        self.determinism_flags = functools.reduce(operator.or_, (int(mjw.DeterminismType[f]) for f in GPU_DETERMINISM[determinism]), 0)
        self._layouts: dict[Template, _Layout] = {}
        self._programs: dict[tuple, Program] = {}  # least recently used first
        self.max_programs = 4  # device memory: older templates' programs are rebuilt if needed
        self.last_overflow = np.zeros(0, np.int64)  # per world, of the latest rollout
        self.overflowed_bodies = 0  # real bodies (not padding) whose buffers overflowed, all rollouts
        self.pair_rebuilds = 0  # programs built again because a batch needed more broadphase pairs than they held

    # ---- host side ----------------------------------------------------------------------
    def _make_layout(self, ref: mujoco.MjModel) -> _Layout:
        ref = copy.copy(ref)  # the writer's model changes with every body written into it
        fields = per_body_fields(ref)
        shared = []
        if not all(f in _ELEMENT_SHAPES for f in fields):
            with wp.ScopedDevice("cpu"):
                shared.append(mjw.put_model(ref))
            for f in fields:  # [1, rows, *element] in MuJoCo Warp
                _ELEMENT_SHAPES[f] = tuple(getattr(shared[0], f).numpy().shape[2:])
        shapes = {f: (np.shape(getattr(ref, f))[0],) + _ELEMENT_SHAPES[f] for f in fields}
        if shared and any(tuple(getattr(shared[0], f).numpy().shape[1:]) != shapes[f] for f in fields):
            raise RuntimeError("MuJoCo Warp lays out a per-body field with rows other than MuJoCo's")
        row_fields = [RowField(f, f, functools.partial(body_value, name=f, shape=shapes[f]), np.dtype(np.float32), shapes[f],
                               None if f == "geom_margin" else f, functools.partial(_rows_value, name=f, shape=shapes[f])) for f in fields]
        return _Layout(ref, fields, shapes, row_fields, shared)

    def host_batch(self, bodies: list[Body], terrain=None, verify: bool = False, compiled: bool = False, keys: list[tuple] | None = None) -> WarpBatch:
        """The bodies (repeats allowed; all must fit the template) on ``terrain``, as host rows
        (one world each); ``compiled``: written through MJCF and the compiler (the oracle).

        ``verify`` also compiles each body, builds its own MuJoCo Warp model and checks that
        every field the batch shares equals the template's, and every per-body row equals
        that model's and the written one."""
        if self.template not in self._layouts:
            grown = bool(self._layouts)
            self._layouts[self.template] = self._make_layout(self.written_model(bodies[0], terrain)[0])
            if grown:
                self.warm(self.template)
        layout = self._layouts[self.template]
        derive = compiled or not self.derive_on_device
        columns, (set_slot, active, nb) = self.body_rows(bodies, terrain, layout.row_fields, compiled, keys, derive=derive)
        if verify:  # (with derive_on_device the derived rows are checked on the device: tests/sim/test_warp_backend.py)
            for i, b in enumerate(distinct(bodies)[0]):
                m = self.compiled_model(b, terrain)[0]
                _verify(layout, m, i)
                for f in layout.fields:
                    if not derive and f in DERIVED_FIELDS:
                        continue
                    if not np.allclose(columns[f][i], body_value(m, f, layout.shapes[f]), rtol=1e-5, atol=1e-6):
                        raise RuntimeError(f"body {i}: written field {f} differs from the compiler's")
        return WarpBatch(
            self.template, {f: columns[f] for f in layout.fields},
            set_slot.astype(np.int32), active.astype(np.float32), nb.astype(np.int32),
            n_bodies=len(bodies), token=next(_TOKENS), growth=self.template_growths,
        )

    @staticmethod
    def host_rows(batch: WarpBatch, start: int, stop: int) -> WarpBatch:
        """Bodies ``start:stop`` of host rows (a batch of its own)."""
        return dataclasses.replace(batch, rows={f: v[start:stop] for f, v in batch.rows.items()}, set_slot=batch.set_slot[start:stop],
                                   hinge_active=batch.hinge_active[start:stop], neighbours=batch.neighbours[start:stop],
                                   n_bodies=stop - start, token=next(_TOKENS))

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
    def warm(self, template: Template) -> None:
        """Load (compile) the kernels of a grown template now, where its first rows are written.

        MuJoCo Warp specialises some of its solver kernels on the model's sizes (nv, nv_pad,
        njmax: the tile Cholesky, the solve megakernel, JTDAJ, the contact Jacobian), so a
        template that grows needs them compiled again: 10 kernel modules, 12.6 s of a program's
        build on an H100 in paper.toml's real command, a ~30-s step where its neighbours took ~10 s
        (bench/RESULTS.md, 2026-12-25).  Rows are written while runs with slack prepare beside a
        step's rollout, so compiling here (a one-world program, dropped at once; kernels are cached
        per process, whatever the number of worlds) overlaps the device's work instead of
        stalling the next launch, which then only captures its graphs."""
        Program(self._layouts[template], template.n_hinges, 1, self, False, warm=True)

    def program(self, template: Template, nworld: int, record: bool = False, batch: WarpBatch | None = None) -> Program:
        """The program of ``template`` at ``nworld`` worlds, built on first use; ``batch``: the
        batch it will run next (a program whose broadphase list cannot hold that batch's pairs
        is built again, sized for them: `warp_program.PairList`)."""
        key = (template, nworld, record)
        program = self._programs.pop(key, None)
        margins = batch_margins([batch]) if batch is not None and self.cut_pairs else None
        before = 0
        if program is not None and program.pairs is not None and batch is not None and not program.pairs.fits(margins):
            before, program = program.pairs.capacity, None
            self.pair_rebuilds += 1
        if program is None:
            if len(self._programs) >= self.max_programs:
                del self._programs[next(iter(self._programs))]
            anticipated = self.anticipated_margins(template) if margins is not None else None  # room for the bodies to come
            program = Program(self._layouts[template], template.n_hinges, nworld, self, record, margins, anticipated, before)
            killpoints.reached("compile")  # its kernels compiled (or loaded) and its program built, nothing run on it yet
        self._programs[key] = program
        return program

    def anticipated_margins(self, template: Template) -> np.ndarray:
        """geom_margin rows (live: 0, parked: PARKED_MARGIN) of the cluster trees the template's
        latest growth was made for (its bodies, the populations and their look-ahead), every
        terrain geom live: the broadphase pairs those bodies may need (a program holds at
        least these, so that the next generations' bodies fit its list: `warp_program.PairList`)."""
        ref = self._layouts[template].reference
        robot = np.flatnonzero(ref.geom_bodyid > 0)  # the template's slots, in slot order
        if len(robot) != template.n_geoms:
            raise RuntimeError("the template model's robot geoms are not its slots")
        first = np.cumsum((0,) + template.geom_slots)
        rows = []
        for tree in self.grown_for if template == self.template else ():
            mapping = self.mapping(tree)
            if mapping is None:
                continue
            row = np.full(ref.ngeom, np.float32(PARKED_MARGIN))
            row[ref.geom_bodyid == 0] = 0.0
            for c, t in enumerate(mapping):
                row[robot[first[t] : first[t] + tree.geoms[c]]] = 0.0
            rows.append(row)
        return np.asarray(rows, np.float32).reshape(len(rows), ref.ngeom)

    concurrent_launches = False  # a program's buffers hold one rollout's results at a time

    @staticmethod
    def launch_many(jobs: list) -> list["Launched"]:
        """Rollouts of several (simulator, batch, learned) started side by side (`launch_together`):
        what `template_backend.submit_together` uses for the backends of one stream."""
        return launch_together(jobs)

    def rollout(self, batch: WarpBatch, learned, record: bool = False):
        """learned [batch_size, 5 * max_sets] -> (fitness [B], nonfinite [B]) as NumPy; with
        ``record`` also the core position [B, T, 3] and the active contact count [B, T]
        after each tick."""
        return self.collect(self.launch(batch, learned, record))

    def launch(self, batch: WarpBatch, learned, record: bool = False) -> "Launched":
        """Start a rollout (on a GPU the graphs run while the host goes on); `collect` waits
        for it.  The next launch of the same program overwrites its results: collect first."""
        return launch_together([(self, batch, learned)], record)[0]

    def collect(self, launched: "Launched"):
        """The results of a `launch` as NumPy (see `rollout`); ``launched.seconds`` then holds
        the device time it took (``launched.load_seconds``: loading its rows before)."""
        program = launched.program
        self.last_overflow = program.overflow()
        self.overflowed_bodies += int(np.count_nonzero(self.last_overflow[: launched.n_bodies]))
        out = (program.read(program.fitness).astype(float), program.read(program.nonfinite).astype(bool))
        if launched.start is not None:
            launched.seconds = wp.get_event_elapsed_time(launched.start, launched.end) / 1e3
            launched.load_seconds = wp.get_event_elapsed_time(launched.loading, launched.start) / 1e3
        if launched.record:
            return (*out, program.read(program.trajectory), program.read(program.contacts))
        return out


def launch_together(jobs: list[tuple[WarpSimulator, WarpBatch, object]], record: bool = False) -> list[Launched]:
    """Start the rollouts of several (simulator, batch, learned) at once: each program's rows
    are loaded on its own stream, then their graphs are launched tick by tick in turn, so
    that on a GPU the programs run side by side (each waits for its own slowest world in
    the solver only).  One program's launch is `WarpSimulator.launch`."""
    programs = []
    for sim, batch, learned in jobs:
        program = sim.program(batch.template, len(batch.set_slot), record, batch)
        timed = program.device.is_cuda
        events = [wp.Event(program.device, enable_timing=True) for _ in range(3)] if timed else [None] * 3
        if timed:  # events on the program's stream: before its rows, before and after its graphs
            program.stream.record_event(events[0])
        program.load([batch])
        if timed:
            program.stream.record_event(events[1])
        programs.append((program, batch, learned, events, time.perf_counter()))
    for program, _, learned, _, _ in programs:
        program.begin(learned)
    for _ in range(programs[0][0].launches if programs else 0):  # the same control ticks in every program
        for program, *_ in programs:
            program.tick()
    launched = []
    for program, batch, _, events, t0 in programs:
        program.finish()
        if events[2] is not None:
            program.stream.record_event(events[2])
        # On Warp's CPU device the launches ran the rollout: its host time after the load is its device time.
        seconds = None if events[2] is not None else time.perf_counter() - t0
        launched.append(Launched(program, batch.n_bodies, record, events[1], events[2], seconds, loading=events[0]))
    return launched


def _verify(layout: _Layout, m: mujoco.MjModel, index: int) -> None:
    with wp.ScopedDevice("cpu"):
        own = mjw.put_model(m)
        if not layout.shared:
            layout.shared.append(mjw.put_model(layout.reference))
    for f in dataclasses.fields(mjw_types.Model):
        name = f.name
        if name.startswith(("cam_", "light_", "mat_")) or name in _VISUAL + _UNUSED_DIFFERENCES:
            continue
        mine, ref = getattr(own, name), getattr(layout.shared[0], name)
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
