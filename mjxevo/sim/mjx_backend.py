"""MJX backend: many different bodies, one compiled, vmapped 30-s rollout.

Every body of a batch is written into the same `Template` (mjxevo.sim.template), compiled
by MuJoCo on the host (so masses, inertias and all derived constants are exact), moved to
MJX and stacked with NumPy along a batch axis.  The rollout is jitted once per
(template, batch size); it takes the stacked model as an *argument*, so a new generation
of bodies is new data, not a new compilation.  `compile_count()` counts traces.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjxevo.body.genotype import Body, add_random_module
from mjxevo.body.layout import layout
from mjxevo.body.mjcf import build_xml, spawn_height
from mjxevo.body.terrain import has_ridges, is_flat, ridge_centres
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import control_step, decode_genes
from mjxevo.linalg import plain_cholesky_in_jax_scipy
from mjxevo.sim import sharding
from mjxevo.sim import template as tmpl

# Parked geoms (the transparent ones) are switched off in MJX by their per-body values:
PARKED_MARGIN = -1e3  # a geom with this margin can never be in contact (MJX-NOTES)
PARKED_CULL_RADIUS = 1e6  # a negative bounding radius ranks its pairs last in max_geom_pairs
# With `max_contact_points` MJX keeps the deepest contact candidates.  A parked geom is a
# 2 mm box inside the robot (a lattice point near its node's origin, in servo1 or the core:
# mjxevo.sim.template), so its terrain candidates are never deeper than a real penetrating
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


def _parked(m: mujoco.MjModel) -> np.ndarray:
    """[ngeom] bool: the template's parked geoms (written transparent by build_xml)."""
    return m.geom_rgba[:, 3] == 0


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
    set_slot: np.ndarray  # [n, H]
    hinge_active: np.ndarray  # [n, H]
    neighbours: np.ndarray  # [n, H, H]
    growth: int  # the template (`template_growths`) the rows were written for

    def __len__(self) -> int:
        return len(self.set_slot)


def padded_rows(arrays: list[np.ndarray], size: int) -> np.ndarray:
    """The arrays' rows in order, padded to ``size`` rows by repeating the first row (a
    template backend's padding worlds: evaluated, never read)."""
    out = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
    return out if len(out) == size else np.concatenate([out, out[np.zeros(size - len(out), int)]])


def _unify_static(m: mujoco.MjModel) -> None:
    """Clear flags MuJoCo derives from values, which MJX would treat as structure."""
    m.body_sameframe[:] = 0
    m.geom_sameframe[:] = 0
    m.site_sameframe[:] = 0
    m.body_simple[:] = 0
    m.dof_simplenum[:] = 0


class TemplateHost:
    """Host side of a template backend (MJX-JAX and MuJoCo Warp share it): the growing
    template, and each body written into it and compiled by MuJoCo C on the host.
    Subclasses move the compiled bodies onto their device (``_template_changed`` drops
    whatever they built for the previous template)."""

    def __init__(
        self,
        body_cfg: BodyConfig,
        terrain: TerrainConfig,
        physics: PhysicsConfig,
        control: ControlConfig,
        fitness: FitnessConfig,
        batch_size: int,
        max_sets: int = 8,
        geom_headroom: int = 1,
        geom_headroom_factor: float = 1.0,
        lookahead_adds: int = 2,
        max_templates: int = 8,
        world: TerrainConfig | None = None,
    ):
        self.body_cfg, self.terrain, self.physics = body_cfg, terrain, physics
        # Box-built hills whose ridges every flat world in this template carries parked, so
        # that bodies on both terrains share one structure (one compile); None: one terrain.
        if world is not None and not has_ridges(world):
            raise ValueError("world: expected box-built hills (terrain hills with hill_geometry boxes)")
        self.world = world
        self.control, self.fitness = control, fitness
        self.batch_size = batch_size
        self.max_sets = max_sets
        self.geom_headroom = geom_headroom
        self.geom_headroom_factor = geom_headroom_factor
        self.lookahead_adds = lookahead_adds
        self.max_templates = max_templates
        self._tight: tmpl.Template | None = None
        self.template: tmpl.Template | None = None
        self.template_growths = 0

    def _template_changed(self) -> None:
        """The template grew: device state built for the old one is stale."""

    # ---- host side: templates and stacking --------------------------------------------
    def fits(self, body: Body) -> bool:
        return self._hosts(layout(body, self.body_cfg.geometry))

    def _hosts(self, lay) -> bool:
        return self.template is not None and tmpl.embed(self.template, lay) is not None

    def fit(self, bodies: list[Body], context: list[Body] = ()) -> list[int]:
        """Grow the template (within the compile budget) to host ``bodies``.

        ``context`` (the current populations) is folded into a growth together with a
        look-ahead of each context body after ``lookahead_adds`` random add-mutations,
        so that one growth covers the next generations too.  Returns the indices of the
        bodies that still do not fit (only once ``max_templates`` is spent).
        """
        geometry = self.body_cfg.geometry
        own = [layout(b, geometry) for b in bodies]  # laid out once, checked before and after growth
        missing = [i for i, lay in enumerate(own) if not self._hosts(lay)]
        if not missing or self.template_growths >= self.max_templates:
            return missing
        rng = np.random.default_rng(self.template_growths)  # deterministic look-ahead
        lays = [own[i] for i in missing] + [layout(b, geometry) for b in context]
        for b in context:
            grown = b.copy()
            for _ in range(self.lookahead_adds):
                if grown.n_modules < self.body_cfg.max_modules:
                    add_random_module(grown, rng, self.body_cfg.brick_probability)
            lays.append(layout(grown, geometry))
        self._tight = tmpl.union(self._tight, lays)
        # Geom headroom from the tight union (not compounded over growths).
        slots = tuple(int(np.ceil(g * self.geom_headroom_factor)) + self.geom_headroom for g in self._tight.geom_slots)
        self.template = tmpl.Template(self._tight.parents, slots)
        self.template_growths += 1
        self._template_changed()
        return [i for i, lay in enumerate(own) if not self._hosts(lay)]

    def body_model(self, body: Body, terrain: TerrainConfig | None = None) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray, np.ndarray]:
        """The body written into the template on ``terrain`` (default: the simulator's):
        (MjModel, set_slot[H], active[H], neighbours[H,H])."""
        terrain = self.terrain if terrain is None else terrain
        lay = layout(body, self.body_cfg.geometry)
        mapping = tmpl.embed(self.template, lay)
        if mapping is None:
            raise ValueError("body does not fit the current template; call fit() first")
        nodes = tmpl.template_nodes(self.template, lay, mapping)
        parked = None
        if self.world is not None and is_flat(terrain):
            parked = self.world
        elif self.world is not None and not (has_ridges(terrain) and len(ridge_centres(terrain)) == len(ridge_centres(self.world))):
            raise ValueError("terrain: a template world with ridge boxes hosts flat worlds and box hills with as many ridges only")
        xml = build_xml(nodes, spawn_height(lay, terrain, self.fitness.spawn_clearance), self.body_cfg, terrain, self.physics, parked)
        m = mujoco.MjModel.from_xml_string(xml)
        _unify_static(m)
        n_h = self.template.n_hinges
        slots = tmpl.hinge_slots(self.template, mapping)
        set_slot = np.zeros(n_h, np.int32)
        active = np.zeros(n_h, bool)
        set_slot[slots] = body.hinge_set_slots()
        active[slots] = True
        neighbours = np.zeros((n_h, n_h), bool)
        own = body.neighbour_matrix(self.control.neighbour_distance)
        neighbours[np.ix_(slots, slots)] = own
        return m, set_slot, active, neighbours

    def distinct_models(self, bodies: list[Body], terrain: TerrainConfig | None = None) -> tuple[list, list[int]]:
        """``body_model`` of each distinct body on ``terrain`` (repeats share one), and each
        body's index into that list.  Every body must fit the template (see ``fit``)."""
        unique: dict[int, int] = {}
        order = [unique.setdefault(id(b), len(unique)) for b in bodies]
        distinct = [None] * len(unique)
        for b in bodies:
            distinct[unique[id(b)]] = b
        return [self.body_model(b, terrain) for b in distinct], order

    def stack(self, bodies: list[Body], context: list[Body] = (), verify: bool = False):
        """Stack bodies (repeats allowed) into one batch of ``batch_size`` (padded with body 0),
        growing the template first if needed.  ``verify`` also checks, per body, that the
        device model shares the template's structure."""
        if not bodies or len(bodies) > self.batch_size:
            raise ValueError(f"batch of {len(bodies)} bodies: allowed 1..{self.batch_size}")
        if self.fit(bodies, context):
            raise ValueError("some bodies do not fit the template and the template budget is spent")
        return self.device_batch([self.host_batch(bodies, verify=verify)], self.batch_size)

    def host_batch(self, bodies: list[Body], terrain: TerrainConfig | None = None, verify: bool = False):
        raise NotImplementedError

    def _check_parts(self, parts: list, size: int) -> int:
        """The bodies of ``parts`` (host rows for `device_batch`), checked to fill 1..``size``
        rows of the current template."""
        n = sum(len(p) for p in parts)
        if not 1 <= n <= size:
            raise ValueError(f"batch of {n} bodies: allowed 1..{size}")
        if any(p.growth != self.template_growths for p in parts):
            raise ValueError("host rows were written for an older template; write them again")
        return n

    def device_batch(self, parts: list, size: int):
        raise NotImplementedError


class MjxSimulator(TemplateHost):
    def __init__(self, *args, unroll: int = 1, devices: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)  # the template parameters: see TemplateHost
        self.unroll = unroll  # physics substeps unrolled per loop iteration (fewer device loop trips)
        self.devices = sharding.local_devices(devices)
        self.sharding = sharding.batch_sharding(self.devices)
        if self.batch_size % len(self.devices):
            raise ValueError(f"batch size {self.batch_size} must be a multiple of the {len(self.devices)} devices")
        self._reference = None
        self._reference_leaves = None
        self._data0 = None
        g = self.body_cfg.geometry
        # Half-diagonals: the core, and the largest box any other geom slot can hold.
        half_diagonal = lambda size: float(np.linalg.norm(np.asarray(size) / 2))  # noqa: E731
        self.core_rbound = half_diagonal((g.core_size,) * 3)
        self.hfield_rbound = max(half_diagonal(v) for v in ((g.brick_size,) * 3, g.servo1_size, g.servo2_size, g.hinge_frame_size))

    def _template_changed(self) -> None:
        self._data0 = None
        self._reference = None

    def host_batch(self, bodies: list[Body], terrain: TerrainConfig | None = None, verify: bool = False) -> HostBatch:
        """The bodies (repeats allowed; all must fit the template) on ``terrain``, as host rows.

        MuJoCo compiles every distinct body on the host; its dynamic MJX fields are read
        straight from the MjModel (put_model runs once per template, for the structure).
        ``verify`` also runs put_model per body and checks the MJX structure is shared.
        """
        built, order = self.distinct_models(bodies, terrain)
        if self._reference is None:
            self._reference = self._make_reference(built[0][0])
            self._data0 = sharding.put_replicated(mjx.make_data(self._reference), self.sharding)
        ref_leaves, treedef, getters = self._reference_leaves
        per_body = [[get(m) for get in getters] for m, *_ in built]
        if verify:
            for i, (m, *_) in enumerate(built):
                if jax.tree.structure(self._put(m)) != treedef:
                    raise RuntimeError(f"body {i} has a different MJX structure than the template's reference")
        idx = np.asarray(order)
        leaves = []
        for k, ref in enumerate(ref_leaves):
            if per_body[0][k] is None:  # not a per-body quantity: broadcast the reference
                leaves.append(None)
            else:
                values = np.stack([np.asarray(v[k], dtype=np.asarray(ref).dtype).reshape(np.shape(ref)) for v in per_body])
                leaves.append(values[idx])
        return HostBatch(leaves, *(np.stack([b[j] for b in built])[idx] for j in (1, 2, 3)), growth=self.template_growths)

    def device_batch(self, parts: list[HostBatch], size: int) -> Batch:
        """One device Batch of ``size`` rows: the parts' rows in order, padded with the first row."""
        n = self._check_parts(parts, size)
        ref_leaves, treedef, _ = self._reference_leaves
        stacked = [
            np.broadcast_to(np.asarray(ref), (size,) + np.shape(ref)) if parts[0].leaves[k] is None else padded_rows([p.leaves[k] for p in parts], size)
            for k, ref in enumerate(ref_leaves)
        ]
        model = jax.tree.unflatten(treedef, stacked)
        arrays = sharding.put_batched(
            (model, padded_rows([p.set_slot for p in parts], size), padded_rows([p.hinge_active for p in parts], size),
             padded_rows([p.neighbours for p in parts], size)),
            self.sharding,
        )
        return Batch(*arrays, n_bodies=n)

    def _put(self, m: mujoco.MjModel) -> mjx.Model:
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
        getters, leaves = [], []
        for path, leaf in paths:
            names = [getattr(k, "name", getattr(k, "key", None)) for k in path]
            leaves.append(leaf)
            getters.append(_field_getter(names))
        self._reference_leaves = (leaves, treedef, getters)
        return ref

    # ---- device side ------------------------------------------------------------------
    def rollout(self, batch: Batch, learned: jax.Array, record: bool = False):
        """learned [batch_size, 5 * max_sets] -> (fitness [B], nonfinite [B]); with ``record``
        also the core position [B, T, 3] and the active contact count [B, T] after each tick,
        with ``record="joints"`` also the template's hinge angles [B, T, H]."""
        # On the CPU, MJX's Cholesky factorisations are traced as plain jnp loops instead of
        # batched LAPACK calls, which can deadlock XLA's 2-thread pool (mjxevo/linalg.py).
        with plain_cholesky_in_jax_scipy(jax.default_backend() == "cpu"):
            return _rollout_batch(
                batch.model, self._data0, batch.set_slot, batch.hinge_active, batch.neighbours, sharding.put_batched(np.asarray(learned, np.float32), self.sharding),
                control=self.control, fitness=self.fitness, joint_range=self.body_cfg.geometry.joint_range,
                genes_per_set=self.control.genes_per_set, substeps=self.physics.substeps(self.control.control_dt), unroll=self.unroll, record=record,
            )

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
