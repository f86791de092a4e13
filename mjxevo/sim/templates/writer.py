"""The template writer: a body's values written straight into its template's compiled model.

A `Template` (mjxevo.sim.templates.template) fixes the structure that MJX and MuJoCo Warp treat as
static; a body only sets values in it: body positions and orientations, geom sizes and
positions, masses and inertias, which slots are live or parked, the touch sites, the
actuator gains, the spawn pose, and what MuJoCo derives from those.  Writing a body used to
mean MJCF text and a MuJoCo compile of the whole padded template (22-41 ms a body, the
hottest line of a GPU study: issue 19).  Here each (template, terrain) is compiled once,
with every node parked, and a body is written into that model in place:

- the values the compiler takes from MJCF are set directly (`BodyArrays`: the body's
  geometry, computed once per morphology and kept with the body);
- what the compiler computes from them is computed as it does: a body's inertial frame
  from its geoms (`mjCBody::InertiaFromGeom`: parallel-axis sum, principal axes by
  `mju_eig3`);
- `mj_setConst` recomputes what MuJoCo derives from them (geom AABBs and bounding radii,
  subtree masses, invweight0, dof_M0, actuator_acc0 / length0), and the model statistics
  (``stat``, dof_length) are computed as MuJoCo's `setStat` does (4.0.1's mj_setConst
  leaves them as compiled);
- the value-derived flags MJX would read as structure are cleared, as for a compiled body.

The compiler stays the oracle: `TemplateHost.compiled_model` builds the same body through
MJCF, and tests/sim/test_writer.py compares every per-world field both ways.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mjxevo.body.mjcf import PARKED_HALF_SIZE, PARKED_MASS, NodeSpec, build_xml, parked_geom
from mjxevo.body.terrain import max_heights_between
from mjxevo.config import BodyConfig, PhysicsConfig, TerrainConfig
from mjxevo.sim.templates import template as tmpl
from mjxevo.sim.templates.body_arrays import BodyArrays, body_arrays, body_arrays_many, box_inertia, neighbours, origin_inertia  # noqa: F401  (re-exported)

IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])
# build_xml's colours: the written model carries them too (a parked geom is the transparent one).
ROOT_RGBA, LIMB_RGBA, PARKED_RGBA = (0.9, 0.9, 0.2, 1.0), (0.3, 0.5, 0.9, 1.0), (0.0, 0.0, 0.0, 0.0)
# A parked geom's margin: it can never be in contact (MJX-NOTES; MuJoCo Warp's plane and box
# culls drop every pair whose distance exceeds the summed margins).  Both backends switch
# parked geoms off through it.
PARKED_MARGIN = -1e3


def parked(m: mujoco.MjModel) -> np.ndarray:
    """[ngeom] bool: the template's parked geoms (the transparent ones, as build_xml and the
    writer colour them)."""
    return m.geom_rgba[..., 3] == 0


# The model fields a body's values go into (mj_setConst derives the rest from them).
WRITTEN_FIELDS = ("body_pos", "body_quat", "body_ipos", "body_iquat", "body_inertia", "body_mass", "geom_size", "geom_pos",
                  "geom_quat", "geom_rgba", "site_pos", "actuator_gainprm", "actuator_biasprm", "qpos0", "qpos_spring")
# What mj_setConst derives from them (every field it sets that a body's values change).
DERIVED_FIELDS = ("geom_aabb", "geom_rbound", "body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0", "actuator_acc0", "actuator_length0",
                  "cam_pos0", "cam_poscom0", "cam_mat0", "light_pos0", "light_poscom0", "light_dir0", "tendon_length0",
                  "tendon_invweight0")
# What `_Model.statistics` computes after it (MuJoCo 4.0.1's mj_setConst leaves it as compiled).
STATISTICS = ("stat", "dof_length")
# Every model field a body changes: the rest are the same for all bodies of a (template,
# terrain), so a template backend reads them once.  geom_margin counts too: the backends
# switch parked geoms off through it.  (tests/sim/test_writer.py checks every field read.)
VARIABLE_FIELDS = frozenset(WRITTEN_FIELDS + DERIVED_FIELDS + STATISTICS + ("geom_margin",))


def unify_static(m: mujoco.MjModel) -> None:
    """Clear flags MuJoCo derives from values, which MJX would treat as structure."""
    m.body_sameframe[:] = 0
    m.geom_sameframe[:] = 0
    m.site_sameframe[:] = 0
    m.body_simple[:] = 0
    m.dof_simplenum[:] = 0


def parked_nodes(template: tmpl.Template) -> list[NodeSpec]:
    """Every node of the template parked: the structure a writer's model is compiled from."""
    first = np.cumsum((0,) + template.geom_slots)
    return [
        NodeSpec(parent, np.zeros(3), IDENTITY_QUAT.copy(), [parked_geom(tmpl.parked_position(first[t] + k)) for k in range(template.geom_slots[t])], False)
        for t, parent in enumerate(template.parents)
    ]


def _as_slice(ids: np.ndarray) -> slice | np.ndarray:
    """``ids`` as a slice when they are consecutive, else as they are."""
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return slice(int(ids[0]), int(ids[0]) + len(ids))
    return ids


class _Model:
    """One compiled (template, terrain) model that bodies are written into, with where each
    template node, geom slot, site and actuator sits in it (found by name)."""

    def __init__(self, xml: str, template: tmpl.Template):
        m = self.model = mujoco.MjModel.from_xml_string(xml)
        unify_static(m)
        self.data = mujoco.MjData(m)
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        B, G, J, S, A = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_SITE,
                         mujoco.mjtObj.mjOBJ_ACTUATOR)
        self.body = np.array([name(B, f"b{t}") for t in range(template.n_nodes)])
        self.geom = np.array([name(G, f"g{t}_{k}") for t in range(template.n_nodes) for k in range(template.geom_slots[t])])
        self.site = np.array([name(S, f"s{t}") for t in range(1, template.n_nodes)], np.intp)
        self.position_servo = np.array([name(A, f"p{t}") for t in range(1, template.n_nodes)], np.intp)
        self.velocity_servo = np.array([name(A, f"v{t}") for t in range(1, template.n_nodes)], np.intp)
        for ids in (self.body, self.geom):
            if (ids < 0).any():
                raise RuntimeError("template model: a node or geom slot is missing its name")
        # Nodes and geom slots lie in order (MuJoCo numbers bodies and geoms depth-first, as
        # build_xml writes them): slices, which are much cheaper to assign than index arrays.
        self.body, self.geom = _as_slice(self.body), _as_slice(self.geom)
        root = name(J, "root")
        self.root_qpos = int(m.jnt_qposadr[root])
        # The arrays a body writes, as views into the model (looked up once, not per body), and
        # their values with every node parked (what `TemplateWriter.values` starts from).
        self.views = {f: getattr(m, f) for f in WRITTEN_FIELDS}
        self.base = {f: np.array(v) for f, v in self.views.items()}
        self.template_wide: dict[str, np.ndarray] = {}  # a backend's reads of fields no body changes, kept

        # What `statistics` needs: the structure, and views of what it reads and sets.
        geom_body = np.array(m.geom_bodyid)
        self.robot_geoms = np.flatnonzero(geom_body > 0)  # boxes: all have a bounding radius
        if not (np.diff(self.robot_geoms) == 1).all() or (np.array(m.geom_rbound)[self.robot_geoms] <= 0).any():
            raise RuntimeError("template model: robot geoms must be consecutive boxes")
        self.robot_geoms = slice(int(self.robot_geoms[0]), int(self.robot_geoms[-1]) + 1)
        if self.robot_geoms != self.geom:
            raise RuntimeError("template model: the robot's geoms must be the template's geom slots, in order")
        robot_body = geom_body[self.robot_geoms]
        self.geom_owner = robot_body
        self.geom_groups = np.flatnonzero(np.r_[True, robot_body[1:] != robot_body[:-1]])  # each body's first robot geom
        self.geom_group_body = robot_body[self.geom_groups]
        jnt_body = np.array(m.jnt_bodyid)
        if len(set(jnt_body.tolist())) != len(jnt_body):
            raise RuntimeError("template model: one joint per body expected")
        self.jnt_body = jnt_body
        parent = np.array(m.body_parentid)[jnt_body]
        self.parent_order = np.argsort(parent, kind="stable")
        sorted_parent = parent[self.parent_order]
        self.parent_groups = np.flatnonzero(np.r_[True, sorted_parent[1:] != sorted_parent[:-1]])
        self.parent_of_group = sorted_parent[self.parent_groups]
        self.parent_of_joint = sorted_parent  # each joint's parent body, in parent order
        # The terrain's geoms never move: their share of the bounding box is fixed.  A geom
        # without a bounding radius (plane, heightfield) counts with a tenth of its size.
        d0 = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d0)
        world = np.flatnonzero(geom_body == 0)
        kind, size, rbound = np.array(m.geom_type)[world], np.array(m.geom_size)[world], np.array(m.geom_rbound)[world]
        finite = (size[:, :2] != 0).any(1)
        radius = np.where(kind == mujoco.mjtGeom.mjGEOM_PLANE, np.where(finite, size[:, :2].max(1) * 0.1, 0.01), 0.0)
        hfield = kind == mujoco.mjtGeom.mjGEOM_HFIELD
        if hfield.any():
            radius[hfield] = np.array(m.hfield_size)[np.array(m.geom_dataid)[world][hfield]].max(1) * 0.1
        radius = np.where(rbound > 0, rbound, radius)
        self.world_box = np.concatenate([d0.geom_xpos[world] - radius[:, None], d0.geom_xpos[world] + radius[:, None]])
        if m.nflex or m.nsite != len(self.site) or m.ntendon:
            raise NotImplementedError("template models with flexes, tendons or other sites: set_statistics does not cover them")
        jnt_type = np.array(m.jnt_type)[np.array(m.dof_jntid)]
        offset = np.arange(m.nv) - np.array(m.jnt_dofadr)[np.array(m.dof_jntid)]
        self.dof_sized = (jnt_type != mujoco.mjtJoint.mjJNT_SLIDE) & ~((jnt_type == mujoco.mjtJoint.mjJNT_FREE) & (offset < 3))
        self.dof_body = np.array(m.dof_bodyid)
        self.mass_diagonal = np.array(m.M_rowadr) + np.array(m.M_rownnz) - 1
        self.data_views = {f: getattr(self.data, f) for f in ("xpos", "xipos", "xanchor", "site_xpos", "geom_xpos", "M")}
        self.stat_views = {"dof_length": m.dof_length}

    def statistics(self, xpos, xipos, anchor, site_xpos, robot, rbound, mass_diagonal, body_mass) -> dict:
        """``stat`` and ``dof_length`` at qpos0 of n bodies, from what `mj_setConst` leaves in
        the data ([n, ...] each), as MuJoCo's `setStat` computes them (MuJoCo 4.0.1's
        mj_setConst leaves them as compiled).  None of the backends' physics reads them
        (MJX's Statistic: 'not used'; MuJoCo Warp: the renderer's extent), but they are
        fields of every body's model all the same."""
        m, n = self.model, len(xpos)
        rbound = rbound[:, :, None]
        world = np.broadcast_to(self.world_box, (n,) + self.world_box.shape)
        points = np.concatenate([xpos[:, 1:], xipos[:, 1:], anchor, site_xpos, robot - rbound, robot + rbound, world], 1)
        lo, hi = points.min(1), points.max(1)
        extent = np.where(hi[:, 0] > lo[:, 0], np.maximum(1e-5, (hi - lo).max(1)), m.stat.extent)
        # A body's size: its largest centre-of-mass distance to its own and its children's
        # joints, and to the far side of its geoms.
        size = np.zeros((n, m.nbody))
        size[:, self.jnt_body] = np.sqrt(((xipos[:, self.jnt_body] - anchor) ** 2).sum(-1))
        to_children = np.sqrt(((xipos[:, self.parent_of_joint] - anchor[:, self.parent_order]) ** 2).sum(-1))
        size[:, self.parent_of_group] = np.maximum(size[:, self.parent_of_group], np.maximum.reduceat(to_children, self.parent_groups, axis=1))
        reach = rbound[:, :, 0] + np.sqrt(((xipos[:, self.geom_owner] - robot) ** 2).sum(-1))
        size[:, self.geom_group_body] = np.maximum(size[:, self.geom_group_body], np.maximum.reduceat(reach, self.geom_groups, axis=1))
        size[:, 0] = 0.0
        size[:, 1:] = np.maximum(size[:, 1:], 1e-5)
        meansize = size[:, 1:].sum(1) / (m.nbody - 1)
        return dict(center=(lo + hi) * 0.5, extent=np.maximum(extent, 2 * meansize), meansize=meansize,
                    meanmass=body_mass[:, 1:].sum(1) / (m.nbody - 1), meaninertia=mass_diagonal.sum(1) / m.nv,
                    dof_length=np.where(self.dof_sized, size[:, self.dof_body], 1.0))

    def set_statistics(self, values: dict, i: int) -> None:
        """Body ``i``'s `statistics` into the model."""
        stat = self.model.stat
        stat.center[:] = values["center"][i]
        stat.extent, stat.meansize = values["extent"][i], values["meansize"][i]
        stat.meanmass, stat.meaninertia = values["meanmass"][i], values["meaninertia"][i]
        self.stat_views["dof_length"][:] = values["dof_length"][i]

    def view(self, field: str) -> np.ndarray:
        """The model's array ``field`` (a view into its memory, kept)."""
        if field not in self.views:
            self.views[field] = getattr(self.model, field)
        return self.views[field]


class BodyValues:
    """The fields of n bodies read as an MjModel's are, each with a leading body axis: the
    written ones from `TemplateWriter.values`, the rest (the same for every body) the
    template model's, broadcast.  What `RowField.read_rows` reads."""

    def __init__(self, n: int, values: dict[str, np.ndarray], model: mujoco.MjModel):
        self.n, self._values, self._model = n, values, model

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._values:
            return self._values[name]
        if name in DERIVED_FIELDS or name in STATISTICS:
            raise AttributeError(f"{name}: derived from the written fields, not held here")
        shared = np.asarray(getattr(self._model, name))
        return np.broadcast_to(shared, (self.n,) + shared.shape)


class TemplateWriter:
    """Writes bodies into one template's compiled models (one per terrain), in place.

    `write` returns the model with the body in it; it stays valid until the next `write`
    on the same terrain, so read what you need off it first.  What a parked node holds is
    the same for every body, so it is computed once here; a body costs the nodes it uses."""

    def __init__(self, template: tmpl.Template, body_cfg: BodyConfig, physics: PhysicsConfig, clearance: float):
        self.template, self.body_cfg, self.physics, self.clearance = template, body_cfg, physics, clearance
        g = body_cfg.geometry
        self.kp, self.kv = float(g.kp), float(g.kv)
        t = template
        self.first_slot = np.cumsum((0,) + t.geom_slots)
        self.n_slots = np.asarray(t.geom_slots, np.intp)
        # Every slot and node parked (the state a body's unused slots and nodes keep).
        self.parked_half = np.full((t.n_geoms, 3), PARKED_HALF_SIZE)
        self.parked_pos = np.array([tmpl.parked_position(k) for k in range(t.n_geoms)], float).reshape(-1, 3)
        self.parked_quat = np.tile(IDENTITY_QUAT, (t.n_geoms, 1))
        self.parked_mass = np.full(t.n_geoms, PARKED_MASS)
        slot_node = np.repeat(np.arange(t.n_nodes), t.geom_slots)
        self.live_rgba = np.where((slot_node == 0)[:, None], ROOT_RGBA, LIMB_RGBA)
        self.parked_rgba = np.tile(PARKED_RGBA, (t.n_geoms, 1))
        # The parked slots' sums, cumulative over slots: a node whose first k slots hold a
        # body's geoms keeps the parked sums of slots k.. (between two cumulative entries).
        parked_diag = box_inertia(self.parked_half, self.parked_mass)
        self.parked_diag = parked_diag
        cumulative = lambda a: np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])  # noqa: E731
        self.cum_mass = cumulative(self.parked_mass)
        self.cum_moment = cumulative(self.parked_mass[:, None] * self.parked_pos)
        self.cum_inertia = cumulative(origin_inertia(self.parked_pos, np.tile(np.eye(3), (t.n_geoms, 1, 1)), parked_diag, self.parked_mass))
        self.parked_inertial = self._parked_inertial()
        self._models: dict[tuple, _Model] = {}

    def model(self, terrain: TerrainConfig, parked_ridges: TerrainConfig | None = None) -> _Model:
        key = (terrain, parked_ridges)
        if key not in self._models:
            xml = build_xml(parked_nodes(self.template), 1.0, self.body_cfg, terrain, self.physics, parked_ridges)
            self._models[key] = _Model(xml, self.template)
        return self._models[key]

    def write(self, arrays: BodyArrays, mapping: list[int], terrain: TerrainConfig,
              parked_ridges: TerrainConfig | None = None) -> mujoco.MjModel:
        """The body (its arrays, and its cluster -> template node ``mapping``) on ``terrain``."""
        return self.write_many([(arrays, mapping)], terrain, parked_ridges, lambda i, m: m, lambda i, m: None)[0]

    def write_many(self, bodies: list[tuple[BodyArrays, list[int]]], terrain: TerrainConfig,
                   parked_ridges: TerrainConfig | None, read, late=None) -> list:
        """``read(i, model)`` of each body ``i`` written into the model, in order; then, with
        ``late``, ``late(i, model)`` of each body with its `STATISTICS` set (computed for all
        bodies at once; the model holds nothing else of the body then).  The arithmetic runs
        over all the bodies at once; only the writes into the model, `mj_setConst` and
        ``read`` run body by body (``read`` must copy what it keeps).  (A reader that derives
        what mj_setConst would itself takes `values` instead: no model is written.)"""
        target, plan, rbound, body_mass = self._planned(bodies, terrain, parked_ridges)
        n, b = len(bodies), target.body
        views, m, data = target.views, target.model, target.data
        v = target.data_views
        kinematics = {f: np.empty((n,) + v[f].shape) for f in ("xpos", "xipos", "xanchor", "site_xpos")}
        robot = np.empty((n,) + v["geom_xpos"][target.robot_geoms].shape)
        mass_diagonal = np.empty((n, m.nv))
        out = []
        for i in range(n):
            for name, where, values in plan:
                views[name][where] = values[i]
            mujoco.mj_setConst(m, data)
            for f, rows in kinematics.items():
                rows[i] = v[f]
            robot[i], mass_diagonal[i] = v["geom_xpos"][target.robot_geoms], v["M"][target.mass_diagonal]
            unify_static(m)  # mj_setConst recomputes the sameframe flags
            out.append(read(i, m))
        if late is not None:  # the statistics of all bodies at once, then what reads them
            masses = np.zeros((n, m.nbody))
            masses[:, b] = body_mass  # the world body weighs nothing
            stats = target.statistics(*kinematics.values(), robot, rbound, mass_diagonal, masses)
            for i in range(n):
                target.set_statistics(stats, i)
                late(i, m)
        return out

    def values(self, bodies: list[tuple[BodyArrays, list[int]]], terrain: TerrainConfig,
               parked_ridges: TerrainConfig | None, dtype=np.float64) -> dict[str, np.ndarray]:
        """The `WRITTEN_FIELDS` of the bodies, each [n, *its shape in the model]: what
        `write_many` writes into the model, for all bodies at once and without the model
        (nothing derived: for a reader that derives the rest itself).  ``dtype``: what the
        reader keeps (float32 for both backends: the values are rounded once, as when read
        off a float64 model, and 900 bodies' arrays are half the memory to fill)."""
        target, plan, _, _ = self._planned(bodies, terrain, parked_ridges, dtype)
        n = len(bodies)
        out: dict[str, np.ndarray] = {}
        for name, where, rows in plan:
            if name not in out:
                base = target.base[name]
                out[name] = np.empty((n,) + base.shape, dtype)
                out[name][...] = base
            out[name][(slice(None),) + (where if isinstance(where, tuple) else (where,))] = rows
        for name in WRITTEN_FIELDS:  # a write left out (tests) keeps the parked template's values
            if name not in out:
                out[name] = np.broadcast_to(target.base[name], (n,) + target.base[name].shape)
        return out

    def _planned(self, bodies: list[tuple[BodyArrays, list[int]]], terrain: TerrainConfig, parked_ridges: TerrainConfig | None,
                 dtype=np.float64):
        """(the terrain's model, the writes [(field, where, [n, ...] values)], robot geoms'
        bounding radii [n, G], node masses [n, T]) of the bodies: all the arithmetic, at once.
        ``dtype``: of the geom slots' values (`values`' own: [n * G] arrays, the largest)."""
        target = self.model(terrain, parked_ridges)
        t, n = self.template, len(bodies)
        G, T = t.n_geoms, t.n_nodes
        nodes = [np.asarray(mp, np.intp) for _, mp in bodies]
        body_of_cluster = np.repeat(np.arange(n), [len(x) for x in nodes])
        flat_nodes = np.concatenate(nodes) + body_of_cluster * T  # (body, node) as one index
        cluster_base = np.cumsum([0] + [len(x) for x in nodes])[:-1]
        geom_base = np.cumsum([0] + [len(a.geom_rank) for a, _ in bodies])[:-1]
        geom_cluster = np.concatenate([a.geom_cluster + base for (a, _), base in zip(bodies, cluster_base)])
        geom_rank = np.concatenate([a.geom_rank for a, _ in bodies])
        cat = lambda name: np.concatenate([getattr(a, name) for a, _ in bodies])  # noqa: E731
        # (body, slot) of every geom of every body: its clusters' slots in their nodes.
        node_of_geom = flat_nodes[geom_cluster]
        slots = (node_of_geom // T) * G + self.first_slot[node_of_geom % T] + geom_rank
        half, pos, quat, rgba = (np.tile(parked.astype(dtype, copy=False), (n, 1)) for parked in (
            self.parked_half, self.parked_pos, self.parked_quat, self.parked_rgba))
        geom_half, geom_pos, geom_quat = cat("geom_half"), cat("geom_pos"), cat("geom_quat")
        half[slots], pos[slots], quat[slots], rgba[slots] = geom_half, geom_pos, geom_quat, self.live_rgba[slots % G]
        # Nodes: the clusters' frames; unused nodes sit at their parent's origin.
        node_pos = np.zeros((n * T, 3))
        node_quat = np.tile(IDENTITY_QUAT, (n * T, 1))
        touch = np.zeros((n * T, 3))
        active = np.zeros(n * T)
        node_pos[flat_nodes], node_quat[flat_nodes], touch[flat_nodes], active[flat_nodes] = (
            cat("cluster_pos"), cat("cluster_quat"), cat("touch_pos"), 1.0)
        # Each root over the terrain as `mjcf.spawn_height` puts it: its resting box's bottom
        # ``clearance`` above the highest ground under it.
        box_min, box_max = cat("bbox_min").reshape(n, 3), cat("bbox_max").reshape(n, 3)
        node_pos[np.arange(n) * T, 2] += max_heights_between(terrain, box_min[:, 0], box_max[:, 0]) + self.clearance - box_min[:, 2]
        inertial = [np.tile(v, (n,) + (1,) * (v.ndim - 1)) for v in self.parked_inertial]
        first = np.concatenate([a.cluster_first_geom + base for (a, _), base in zip(bodies, geom_base)])
        hosted = self._inertial(flat_nodes % T, np.concatenate([np.diff(np.append(a.cluster_first_geom, len(a.geom_rank))) for a, _ in bodies]),
                                cat("cluster_mass"), cat("cluster_moment"), cat("cluster_inertia"),
                                geom_pos[first], geom_quat[first], cat("geom_diag")[first])
        for full, mine in zip(inertial, hosted):
            full[flat_nodes] = mine
        shaped = lambda a: a.reshape((n, -1) + a.shape[1:])  # noqa: E731
        half, pos, quat, rgba, node_pos, node_quat, touch, active = map(shaped, (half, pos, quat, rgba, node_pos, node_quat, touch, active))
        ipos, iquat, inertia, body_mass = map(shaped, inertial)
        root = np.concatenate([node_pos[:, 0], node_quat[:, 0]], 1)
        rbound = np.sqrt((half * half).sum(-1))
        on = active[:, 1:]
        b, gid, site, p, v, q = target.body, target.geom, target.site, target.position_servo, target.velocity_servo, target.root_qpos
        plan = self._plan([  # (field, where in it, [n, ...] values): every value a body sets
            ("body_pos", b, node_pos), ("body_quat", b, node_quat), ("body_ipos", b, ipos), ("body_iquat", b, iquat),
            ("body_inertia", b, inertia), ("body_mass", b, body_mass),
            ("geom_size", gid, half), ("geom_pos", gid, pos), ("geom_quat", gid, quat), ("geom_rgba", gid, rgba),
            ("site_pos", site, touch[:, 1:]),
            ("actuator_gainprm", (p, 0), self.kp * on), ("actuator_biasprm", (p, 1), -self.kp * on),
            ("actuator_gainprm", (v, 0), self.kv * on), ("actuator_biasprm", (v, 2), -self.kv * on),
            ("qpos0", slice(q, q + 7), root), ("qpos_spring", slice(q, q + 7), root),
        ])
        return target, plan, rbound, body_mass

    @staticmethod
    def _plan(plan: list) -> list:
        """The writes of `write_many` (a hook for tests that leave one of them out)."""
        return plan

    def _parked_inertial(self):
        """(ipos, iquat, inertia, mass) of every node with all its slots parked, in the
        compiler's own order of operations (geom by geom, about the centre of mass): the
        principal frame of a node of equal moments (two parked boxes) is not unique, and
        this way it is the compiler's choice."""
        t = self.template
        ipos, iquat, principal, total = np.zeros((t.n_nodes, 3)), np.zeros((t.n_nodes, 4)), np.zeros((t.n_nodes, 3)), np.zeros(t.n_nodes)
        eigvec = np.empty(9)
        for node in range(t.n_nodes):
            slots = range(self.first_slot[node], self.first_slot[node + 1])
            if len(slots) == 1:
                k = slots[0]
                ipos[node], iquat[node], principal[node], total[node] = self.parked_pos[k], IDENTITY_QUAT, self.parked_diag[k], PARKED_MASS
                continue
            mass, com = 0.0, np.zeros(3)
            for k in slots:
                mass += self.parked_mass[k]
                com += self.parked_mass[k] * self.parked_pos[k]
            centre = com / mass
            about = np.zeros((3, 3))
            for k in slots:
                d = self.parked_pos[k] - centre
                about += np.diag(self.parked_diag[k]) + self.parked_mass[k] * (d @ d * np.eye(3) - np.outer(d, d))
            mujoco.mju_eig3(principal[node], eigvec, iquat[node], about.reshape(9))
            ipos[node], total[node] = centre, mass
        return ipos, iquat, principal, total

    def _inertial(self, nodes, k, mass, moment, inertia, one_pos=None, one_quat=None, one_diag=None):
        """(ipos, iquat, inertia, mass) of template ``nodes`` whose first ``k`` slots hold a
        body cluster's geoms (their summed ``mass``, ``moment`` and ``inertia`` about the
        node's origin; the rest of the node's slots parked), as MuJoCo's compiler computes a
        body's inertial frame from its geoms (`mjCBody::InertiaFromGeom`): the mass-weighted
        centre, the inertia moved there (parallel axes), principal axes by `mju_eig3`; a node
        of a single slot takes its geom's frame (``one_*``: that geom's, for hosted nodes)."""
        start, end = self.first_slot[nodes] + k, self.first_slot[nodes + 1]
        total_mass = mass + self.cum_mass[end] - self.cum_mass[start]
        ipos = (moment + self.cum_moment[end] - self.cum_moment[start]) / total_mass[:, None]
        about = inertia + self.cum_inertia[end] - self.cum_inertia[start]
        about -= total_mass[:, None, None] * ((ipos * ipos).sum(1)[:, None, None] * np.eye(3) - ipos[:, :, None] * ipos[:, None, :])
        about = about.reshape(-1, 9)
        iquat = np.empty((len(nodes), 4))
        principal = np.empty((len(nodes), 3))
        eigvec = np.empty(9)
        single = self.n_slots[nodes] == 1
        for j in range(len(nodes)):
            if single[j]:
                if one_pos is None:  # parked: the slot's own box
                    slot = self.first_slot[nodes[j]]
                    ipos[j], iquat[j], principal[j] = self.parked_pos[slot], self.parked_quat[slot], self.parked_diag[slot]
                else:
                    ipos[j], iquat[j], principal[j] = one_pos[j], one_quat[j], one_diag[j]
            else:
                mujoco.mju_eig3(principal[j], eigvec, iquat[j], about[j])
        return ipos, iquat, principal, total_mass


__all__ = ["BodyValues", "PARKED_MARGIN", "STATISTICS", "parked", "VARIABLE_FIELDS", "BodyArrays", "TemplateWriter", "body_arrays", "neighbours", "parked_nodes", "unify_static"]
