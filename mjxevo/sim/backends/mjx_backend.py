"""MJX backend: many different bodies, one compiled, vmapped 30-s rollout.

Every body of a batch is written into the same `Template` (mjxevo.sim.templates.template) on the host
(`TemplateHost`: values written into the template's compiled model, constants recomputed by
MuJoCo), moved to MJX and stacked with NumPy along a batch axis.  The rollout is jitted once per
(template, batch size); it takes the stacked model as an *argument*, so a new generation
of bodies is new data, not a new compilation.  `compile_count()` counts traces.
"""

from __future__ import annotations

import functools
import threading
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjxevo.body.genotype import Body
from mjxevo.config import TerrainConfig
from mjxevo.control import control_step, decode_genes
from mjxevo.linalg import plain_cholesky_in_jax_scipy
from mjxevo.sim.backends import sharding
from mjxevo.sim.templates.collision_pairs import numpy_collision_pairs
from mjxevo.sim.templates.derive import Derivation
from mjxevo.sim.templates.template_host import RowField, TemplateHost, distinct, padded_rows
from mjxevo.sim.templates.writer import DERIVED_FIELDS, PARKED_MARGIN, STATISTICS, parked as _parked

# Parked geoms (the transparent ones) are switched off in MJX by their per-body values:
PARKED_CULL_RADIUS = 1e6  # a negative bounding radius ranks its pairs last in max_geom_pairs
# With `max_contact_points` MJX keeps the deepest contact candidates.  A parked geom is a
# 2 mm box inside the robot (a lattice point near its node's origin, in servo1 or the core:
# mjxevo.sim.templates.template), so its terrain candidates are never deeper than a real penetrating
# contact, and parked boxes never touch each other.  (Moving parked geoms away does not
# work: a flipped body would carry them under the ground.)


# MJX culls box-box pairs to the `max_geom_pairs` nearest (bounding spheres) per collision
# group, and groups pairs by (geom types, data ids, condim).  Ridge boxes are 40 m wide, so
# every robot-ridge pair's sphere gap is about -20 m and would rank before every robot-robot
# pair: with self-collision on, robot-robot pairs would never be kept on hills.  Box geoms
# carry no data (id -1, read by nothing else in MJX for boxes), so tagging the terrain's
# boxes gives robot-terrain pairs a cull group of their own (tests/sim/test_mjx_backend.py).
TERRAIN_BOX_DATAID = 0


def terrain_box_cull_group(m: mujoco.MjModel) -> np.ndarray:
    """[ngeom] geom_dataid for MJX with the terrain's (world body's) boxes tagged."""
    dataid = np.array(m.geom_dataid)
    terrain_boxes = (m.geom_bodyid == 0) & (m.geom_type == mujoco.mjtGeom.mjGEOM_BOX)
    dataid[terrain_boxes] = TERRAIN_BOX_DATAID
    return dataid


_COMPILES = {"count": 0}


def compile_count() -> int:
    """How many times a rollout has been traced (= compiled) in this process."""
    return _COMPILES["count"]


@dataclass(frozen=True)
class Batch:
    """A stacked batch of bodies in one template, ready for `rollout`."""

    model: mjx.Model  # every dynamic leaf has a leading batch axis
    set_slot: jax.Array  # [B, H] parameter-set slot of each template hinge
    hinge_active: jax.Array  # [B, H] bool
    neighbours: jax.Array  # [B, H, H] bool
    n_bodies: int  # real bodies; the rest of the batch repeats body 0


@dataclass(frozen=True)
class HostBatch:
    """Bodies written into the template, on the host: rows that `MjxSimulator.device_batch`
    concatenates (with other HostBatches) into one device Batch."""

    leaves: list  # per MJX model leaf: [n, ...] per-body values, or None (template-wide)
    bounds: np.ndarray  # [n, 7] each body's terrain's `Derivation.terrain_bounds` (for deriving on the device)
    set_slot: np.ndarray  # [n, H]
    hinge_active: np.ndarray  # [n, H]
    neighbours: np.ndarray  # [n, H, H]
    growth: int  # the template (`template_growths`) the rows were written for

    def __len__(self) -> int:
        return len(self.set_slot)


class MjxSimulator(TemplateHost):
    """The template backend on MJX-JAX (see the module docstring).

    ``derive_on_device``: what mj_setConst derives from a body's values (subtree masses,
    invweight0, actuator_acc0, geom bounds, the statistics) is computed for every world of a
    batch on the device (`mjxevo.sim.templates.derive`) when the batch is built, and the host writes the
    values only; False: the host's mj_setConst, body by body.  None: on a GPU, the device."""

    def __init__(self, *args, unroll: int = 1, devices: int | None = None, derive_on_device: bool | None = None, **kwargs):
        super().__init__(*args, **kwargs)  # the template parameters: see TemplateHost
        if self.physics.noslip_iterations:
            # MJX's JAX implementation has no no-slip pass: it would run other physics than asked.
            raise ValueError(f"--backend mjx: MJX's JAX implementation ignores noslip_iterations ({self.physics.noslip_iterations} asked "
                             f"by physics {self.physics.name!r}); use --backend warp or mujoco, which run them")
        self.unroll = unroll  # physics substeps unrolled per loop iteration (fewer device loop trips)
        self.devices = sharding.local_devices(devices)
        self.sharding = sharding.batch_sharding(self.devices)
        if self.batch_size % len(self.devices):
            raise ValueError(f"batch size {self.batch_size} must be a multiple of the {len(self.devices)} devices")
        self._reference = None
        self._reference_leaves = None
        self._data0 = None
        self._derivation = None
        self.derive_on_device = jax.default_backend() != "cpu" if derive_on_device is None else derive_on_device
        g = self.body_cfg.geometry
        # Half-diagonals: the core, and the largest box any other geom slot can hold.
        half_diagonal = lambda size: float(np.linalg.norm(np.asarray(size) / 2))  # noqa: E731
        self.core_rbound = half_diagonal((g.core_size,) * 3)
        self.hfield_rbound = max(half_diagonal(v) for v in ((g.brick_size,) * 3, g.servo1_size, g.servo2_size, g.hinge_frame_size))

    def _template_changed(self) -> None:
        self._data0 = None
        self._reference = None
        self._derivation = None

    def host_batch(self, bodies: list[Body], terrain: TerrainConfig | None = None, verify: bool = False,
                   compiled: bool = False, keys: list[tuple] | None = None) -> HostBatch:
        """The bodies (repeats allowed; all must fit the template) on ``terrain``, as host rows.

        Each distinct body is written into the template's model (``compiled``: through
        MJCF and the compiler, the oracle); its per-body MJX leaves are read straight off
        that MjModel (put_model runs once per template, for the structure).  ``verify``
        also compiles every body and checks that its rows equal the written ones and that
        put_model of it has the template's MJX structure."""
        terrain = self.terrain if terrain is None else terrain
        if self._reference is None:
            self._make_reference(self.written_model(bodies[0], terrain)[0])
        target = self.writer.model(terrain, self.parked_ridges(terrain))
        if self._derivation is None:
            self._derivation = Derivation(target, -PARKED_CULL_RADIUS)
        derive = compiled or not self.derive_on_device
        columns, (set_slot, active, nb) = self.body_rows(bodies, terrain, self._row_fields, compiled, keys, derive=derive)
        if not derive:
            # The device derives the rows a body changes; the rest of these leaves (the
            # terrain's geoms, the lights) are the terrain model's, the same for every body.
            for f in self._row_fields:
                if f.field in DERIVED_FIELDS or f.field in STATISTICS:
                    cached = "derive:" + f.key
                    if cached not in target.template_wide:
                        target.template_wide[cached] = f.read(target.model)
                    columns[f.key] = np.broadcast_to(target.template_wide[cached], (len(bodies),) + f.shape)
        if verify:
            oracle, *_ = self.body_rows(bodies, terrain, self._row_fields, compiled=True)
            for f in self._row_fields:
                if not derive and (f.field in DERIVED_FIELDS or f.field in STATISTICS):
                    continue  # derived on the device (checked there: tests/sim/test_derive.py)
                for i, (a, b) in enumerate(zip(columns[f.key], oracle[f.key])):
                    if not np.allclose(a, b, rtol=1e-5, atol=1e-6):
                        raise RuntimeError(f"body {i}: written leaf {f.key} differs from the compiler's")
            _, treedef, _ = self._reference_leaves
            for i, b in enumerate(distinct(bodies)[0]):
                if jax.tree.structure(self._put(self.compiled_model(b, terrain)[0])) != treedef:
                    raise RuntimeError(f"body {i} has a different MJX structure than the template's reference")
        leaves = [None if spec is None else columns[spec.key] for spec in self._leaf_specs]
        bounds = np.broadcast_to(Derivation.terrain_bounds(target), (len(bodies), 7))
        return HostBatch(leaves, bounds, set_slot, active, nb, growth=self.template_growths)

    @staticmethod
    def host_rows(batch: HostBatch, start: int, stop: int) -> HostBatch:
        """Bodies ``start:stop`` of host rows (a batch of its own)."""
        return HostBatch([None if leaf is None else leaf[start:stop] for leaf in batch.leaves], batch.bounds[start:stop], batch.set_slot[start:stop],
                         batch.hinge_active[start:stop], batch.neighbours[start:stop], growth=batch.growth)

    def device_batch(self, parts: list[HostBatch], size: int) -> Batch:
        """One device Batch of ``size`` rows: the parts' rows in order, padded with the first row."""
        n = self._check_parts(parts, size)
        ref_leaves, treedef, _ = self._reference_leaves
        stacked = [
            np.broadcast_to(ref, (size,) + np.shape(ref)) if parts[0].leaves[k] is None else padded_rows([p.leaves[k] for p in parts], size)
            for k, ref in enumerate(self._reference_host)
        ]
        model = jax.tree.unflatten(treedef, stacked)
        model, bounds, *arrays = sharding.put_batched(
            (model, padded_rows([p.bounds for p in parts], size), padded_rows([p.set_slot for p in parts], size),
             padded_rows([p.hinge_active for p in parts], size), padded_rows([p.neighbours for p in parts], size)),
            self.sharding,
        )
        if self.derive_on_device:
            # Every world, always: a body's model never depends on what else its batch holds.
            model = self._derivation.batch(model, bounds)
        return Batch(model, *arrays, n_bodies=n)

    def _put(self, m: mujoco.MjModel) -> mjx.Model:
        with numpy_collision_pairs(put_model=True):  # MJX's own pair loops: seconds a template (mjxevo.sim.templates.collision_pairs)
            mx = mjx.put_model(m)
        rb = np.asarray(mx._impl.geom_rbound_hfield).copy()
        # Robot geoms follow the terrain's: the core box is the first (the root cluster's
        # first geom); any other slot can hold at most a brick, the largest other module box.
        first = int(np.argmax(m.geom_bodyid > 0))
        rb[first] = self.core_rbound
        rb[first + 1 :] = self.hfield_rbound
        return mx.replace(geom_dataid=terrain_box_cull_group(m), _impl=mx._impl.replace(geom_rbound_hfield=rb))

    def _make_reference(self, m: mujoco.MjModel) -> mjx.Model:
        """The template's MJX model, and for each leaf how to read it off a body's MjModel."""
        ref = self._put(m)
        paths, treedef = jax.tree_util.tree_flatten_with_path(ref)
        getters, leaves, names = [], [], []
        for path, leaf in paths:
            path_names = [getattr(k, "name", getattr(k, "key", None)) for k in path]
            leaves.append(leaf)
            names.append(".".join(str(n) for n in path_names))
            getters.append(_field_getter(path_names))
        self._reference_leaves = (leaves, treedef, getters)
        self._reference_host = [np.asarray(leaf) for leaf in leaves]  # template-wide leaves, read once
        # How to read each per-body leaf (dtype and shape fixed here: no device reads per body).
        self._leaf_specs = [
            None if get(m) is None else RowField(
                name, name.split(".")[0], functools.partial(_read_leaf, get=get, dtype=np.dtype(leaf.dtype), shape=tuple(leaf.shape)),
                np.dtype(leaf.dtype), tuple(leaf.shape), name if name in _PLAIN_FIELDS else None,
                functools.partial(_read_rows, get=get, dtype=np.dtype(leaf.dtype), shape=tuple(leaf.shape)))
            for name, get, leaf in zip(names, getters, leaves)
        ]
        self._row_fields = [f for f in self._leaf_specs if f is not None]
        self._reference = ref
        with numpy_collision_pairs():
            self._data0 = sharding.put_replicated(mjx.make_data(ref), self.sharding)
        return ref

    # ---- device side ------------------------------------------------------------------
    def rollout(self, batch: Batch, learned: jax.Array, record: bool = False):
        """learned [batch_size, 5 * max_sets] -> (fitness [B], nonfinite [B]); with ``record``
        also the core position [B, T, 3] and the active contact count [B, T] after each tick,
        with ``record="joints"`` also the template's hinge angles [B, T, H]."""
        # On the CPU, MJX's Cholesky factorisations are traced as plain jnp loops instead of
        # batched LAPACK calls, which can deadlock XLA's 2-thread pool (mjxevo/linalg.py).
        with plain_cholesky_in_jax_scipy(jax.default_backend() == "cpu"), numpy_collision_pairs():  # (both matter when it traces)
            return _rollout_batch(
                batch.model, self._data0, batch.set_slot, batch.hinge_active, batch.neighbours, sharding.put_batched(np.asarray(learned, np.float32), self.sharding),
                control=self.control, fitness=self.fitness, joint_range=self.body_cfg.geometry.joint_range,
                genes_per_set=self.control.genes_per_set, substeps=self.physics.substeps(self.control.control_dt), unroll=self.unroll, record=record,
            )

    concurrent_launches = True  # every launch has buffers of its own

    def launch(self, batch: Batch, learned) -> "_Launched":
        """`rollout`, started: JAX dispatches it and returns; `collect` waits for the results."""
        return _Launched(self.rollout(batch, learned))

    @staticmethod
    def collect(launched: "_Launched") -> tuple[np.ndarray, np.ndarray]:
        out = tuple(np.asarray(x) for x in launched.outputs)
        launched.watcher.join()
        return out

    def evaluate(self, bodies: list[Body], learned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Convenience: any number of (body, learned vector) pairs, in batches of batch_size."""
        fit, bad = [], []
        for s in range(0, len(bodies), self.batch_size):
            chunk = bodies[s : s + self.batch_size]
            batch = self.stack(chunk)
            x = np.zeros((self.batch_size, learned.shape[1]), np.float32)
            x[: len(chunk)] = learned[s : s + len(chunk)]
            f, nf = self.rollout(batch, x)
            fit.append(np.asarray(f)[: len(chunk)])
            bad.append(np.asarray(nf)[: len(chunk)])
        return np.concatenate(fit), np.concatenate(bad)


class _Launched:
    """A dispatched rollout; a watcher thread notes when the device has finished it, so that
    ``seconds`` is the device's time whenever the host asks for the results."""

    def __init__(self, outputs):
        self.outputs, self.seconds = outputs, None
        t0 = time.perf_counter()

        def watch():
            jax.block_until_ready(outputs)
            self.seconds = time.perf_counter() - t0

        self.watcher = threading.Thread(target=watch, name="mjx-rollout", daemon=True)
        self.watcher.start()


def _read_leaf(m: mujoco.MjModel, get, dtype: np.dtype, shape: tuple) -> np.ndarray:
    """A per-body MJX leaf of a (written or compiled) model, copied."""
    return np.array(get(m), dtype=dtype).reshape(shape)


def _read_rows(values, get, dtype: np.dtype, shape: tuple) -> np.ndarray:
    """A per-body MJX leaf of n bodies' written values (`writer.BodyValues`): [n, *shape]."""
    return np.asarray(get(values), dtype=dtype).reshape((values.n,) + shape)


# Leaves read off the MjModel as they are (`_field_getter`'s last case): every top-level
# model field but the ones it transforms.
_PLAIN_FIELDS = frozenset(f for f in dir(mujoco.MjModel) if not f.startswith("_") and f not in ("geom_rbound", "geom_margin", "opt", "stat"))


def _field_getter(names: list[str]):
    """Read an MJX leaf (by its path) from a MuJoCo model; None for template-wide leaves."""
    if any(n.startswith("_") for n in names):
        return lambda m: None  # MJX-private fields (solver options, sizes): same for all bodies
    if names[0] in ("opt", "stat"):
        return lambda m: getattr(getattr(m, names[0]), names[1])
    if names[0] == "geom_rbound":
        # Bounding spheres only serve MJX's pair cull (max_geom_pairs): a negative radius
        # ranks a parked geom's pairs last, so they never take a real pair's place.
        return lambda m: np.where(_parked(m), -PARKED_CULL_RADIUS, m.geom_rbound)
    if names[0] == "geom_margin":
        return lambda m: np.where(_parked(m), PARKED_MARGIN, m.geom_margin)
    return lambda m: getattr(m, names[0])


def rollout_one(model, data0, set_slot, hinge_active, neighbours, learned, *, control, fitness, joint_range, genes_per_set, substeps, unroll, record):
    """One body, one controller: the 30-s closed-loop rollout. Pure and traceable."""
    sets = learned.reshape(-1, genes_per_set)
    genes = sets[set_slot] * hinge_active[:, None]
    params = decode_genes(genes, jnp)
    n_h = set_slot.shape[0]
    data = data0.replace(qpos=model.qpos0)
    mask = hinge_active.astype(data.qpos.dtype)

    def physics_step(_, d):
        return mjx.step(model, d)

    def control_tick(carry, _):
        d, phase = carry
        touch = d.sensordata[:n_h]
        target, phase = control_step(phase, touch, params, neighbours, control, joint_range, jnp)
        d = d.replace(ctrl=d.ctrl.at[0::2].set(target * mask))
        d = jax.lax.fori_loop(0, substeps, physics_step, d, unroll=unroll)
        recorded = (d.qpos[:3], active_contacts(d)) + ((d.qpos[7:],) if record == "joints" else ())
        return (d, phase), (recorded if record else None)

    (data, _), traj = jax.lax.scan(control_tick, (data, jnp.zeros(n_h, data.qpos.dtype)), None, length=control.control_steps)
    end = data.qpos[:3]
    nonfinite = ~jnp.all(jnp.isfinite(data.qpos))
    fell = end[2] < fitness.fall_z
    score = jnp.where(nonfinite | fell, 0.0, end[0] - model.qpos0[0])
    score = jnp.where(jnp.isfinite(score), score, 0.0)
    return (score, nonfinite, *traj) if record else (score, nonfinite)


def active_contacts(d) -> jax.Array:
    """Contacts that generate force in this state (dist below the included margin).

    With `max_contacts` = K, a count of K means the cap may have dropped a real contact."""
    contact = d._impl.contact
    return jnp.sum(contact.dist < contact.includemargin)



@functools.partial(jax.jit, static_argnames=("control", "fitness", "joint_range", "genes_per_set", "substeps", "unroll", "record"))
def _rollout_batch(model, data0, set_slot, hinge_active, neighbours, learned, *, control, fitness, joint_range, genes_per_set, substeps, unroll, record):
    _COMPILES["count"] += 1  # runs at trace time only
    fn = functools.partial(
        rollout_one, control=control, fitness=fitness, joint_range=joint_range, genes_per_set=genes_per_set,
        substeps=substeps, unroll=unroll, record=record,
    )
    return jax.vmap(fn, in_axes=(0, None, 0, 0, 0, 0))(model, data0, set_slot, hinge_active, neighbours, learned)
