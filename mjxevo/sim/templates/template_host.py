"""The host side of a template backend, shared by MJX and MuJoCo Warp: the growing template,
and bodies written into it as rows (one per body) of the fields a body may change.

`TemplateHost` owns the template (`fit` grows it for the populations ahead, within a budget
of growths), where each body sits in it (a memo of embeddings per template), and the
`TemplateWriter` that writes a body's values into the template's compiled model without
compiling the body (mjxevo.sim.templates.writer).  A backend's simulator subclasses it and says how to
read its rows off a written model (`_read_rows`) and how to move rows to its device.
`compiled_model` is the oracle: the same body written through MJCF and compiled by MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

from mjxevo.body.genotype import Body, add_random_modules
from mjxevo.body.layout import layout
from mjxevo.body.mjcf import build_xml, spawn_height
from mjxevo.body.terrain import has_ridges, is_flat, ridge_centres
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.sim.templates import template as tmpl
from mjxevo.sim.templates import writer as W


def padded_rows(arrays: list[np.ndarray], size: int) -> np.ndarray:
    """The arrays' rows in order, padded to ``size`` rows by repeating the first row (a
    template backend's padding worlds: evaluated, never read)."""
    out = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
    return out if len(out) == size else np.concatenate([out, out[np.zeros(size - len(out), int)]])


def distinct(bodies: list[Body]) -> tuple[list[Body], np.ndarray]:
    """Each distinct body object once (repeats share one row), and each body's index into them."""
    unique: dict[int, int] = {}
    order = np.array([unique.setdefault(id(b), len(unique)) for b in bodies], np.intp)
    out = [None] * len(unique)
    for b in bodies:
        out[unique[id(b)]] = b
    return out, order


@dataclass(frozen=True)
class RowField:
    """One per-body array a backend reads off a body's model: ``read(model)`` (a copy, of
    ``dtype`` and ``shape``), ``key`` naming it, ``field`` the MjModel field it comes from;
    ``copy_of``: that field when the row is its values as they are (a faster read)."""

    key: str
    field: str
    read: Callable
    dtype: np.dtype
    shape: tuple
    copy_of: str | None = None
    read_rows: Callable | None = None  # of `writer.BodyValues` (n bodies at once) -> [n, *shape]


class TemplateHost:
    """The growing template and the writing of bodies into it (see the module docstring).
    Subclasses move the rows onto their device (``_template_changed`` drops whatever they
    built for the previous template)."""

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
        self.grown_for: list[tmpl.ClusterTree] = []  # the cluster trees of the latest growth: its bodies, populations, look-ahead
        self._writer: W.TemplateWriter | None = None
        self._mappings: dict[tmpl.ClusterTree, list[int] | None] = {}  # of self._writer's template

    def _template_changed(self) -> None:
        """The template grew: device state built for the old one is stale."""

    # ---- the template -------------------------------------------------------------------------
    def arrays(self, body: Body, key: tuple | None = None) -> W.BodyArrays:
        return W.body_arrays(body, self.body_cfg.geometry, key)

    @property
    def writer(self) -> W.TemplateWriter:
        """The writer of the current template (a restored or grown template gets a new one)."""
        if self._writer is None or self._writer.template != self.template:
            if self.template is None:
                raise ValueError("no template yet; call fit() first")
            self._writer = W.TemplateWriter(self.template, self.body_cfg, self.physics, self.fitness.spawn_clearance)
            self._mappings = {}
        return self._writer

    def mapping(self, tree: tmpl.ClusterTree) -> list[int] | None:
        """Template node of each cluster of a body with this cluster tree (None: it does not fit)."""
        if self.template is None:
            return None
        self.writer  # noqa: B018  (resets the memo when the template changed)
        if tree not in self._mappings:
            self._mappings[tree] = tmpl.embed(self.template, tree)
        return self._mappings[tree]

    def fits(self, body: Body) -> bool:
        return self.mapping(self.arrays(body).tree) is not None

    def fit(self, bodies: list[Body], context: list[Body] = (), keys: list[tuple] | None = None) -> list[int]:
        """Grow the template (within the compile budget) to host ``bodies``.

        ``context`` (the current populations) is folded into a growth together with a
        look-ahead of each context body after ``lookahead_adds`` random add-mutations,
        so that one growth covers the next generations too.  Returns the indices of the
        bodies that still do not fit (only once ``max_templates`` is spent).  ``keys``: the
        bodies' `Body.morphology_key`, if the caller has them.
        """
        own = [a.tree for a in W.body_arrays_many(bodies, self.body_cfg.geometry, keys)]
        missing = [i for i, tree in enumerate(own) if self.mapping(tree) is None]
        if not missing or self.template_growths >= self.max_templates:
            return missing
        rng = np.random.default_rng(self.template_growths)  # deterministic look-ahead
        trees = [own[i] for i in missing] + [tmpl.body_cluster_tree(b) for b in context]
        for b in context:
            grown = b.copy()
            add_random_modules(grown, rng, self.lookahead_adds, self.body_cfg.brick_probability, self.body_cfg.max_modules)
            trees.append(tmpl.body_cluster_tree(grown))
        self._tight = tmpl.union(self._tight, trees)
        self.grown_for = trees  # what the growth anticipated (for sizing what depends on the bodies to come)
        # Geom headroom from the tight union (not compounded over growths).
        slots = tuple(int(np.ceil(g * self.geom_headroom_factor)) + self.geom_headroom for g in self._tight.geom_slots)
        self.template = tmpl.Template(self._tight.parents, slots)
        self.template_growths += 1
        self._template_changed()
        return [i for i, tree in enumerate(own) if self.mapping(tree) is None]

    # ---- a body in the template ----------------------------------------------------------------
    def parked_ridges(self, terrain: TerrainConfig) -> TerrainConfig | None:
        """The hills whose ridge boxes a world on ``terrain`` carries parked (flat worlds of a
        template that also hosts box hills), or None."""
        if self.world is not None and is_flat(terrain):
            return self.world
        if self.world is not None and not (has_ridges(terrain) and len(ridge_centres(terrain)) == len(ridge_centres(self.world))):
            raise ValueError("terrain: a template world with ridge boxes hosts flat worlds and box hills with as many ridges only")
        return None

    def controller_rows(self, body: Body, mapping: list[int], own_neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(set_slot[H], active[H], neighbours[H, H]) of the body's hinges in the template."""
        return tuple(rows[0] for rows in self.controller_rows_many([body], [mapping], [own_neighbours]))

    def controller_rows_many(self, bodies: list[Body], mappings: list[list[int]], own_neighbours: list[np.ndarray]):
        """`controller_rows` of n bodies at once: (set_slot [n, H], active [n, H], neighbours [n, H, H])."""
        n, n_h = len(bodies), self.template.n_hinges
        slots = [tmpl.hinge_slots(self.template, mp) for mp in mappings]
        counts = np.array([len(s) for s in slots])
        body = np.repeat(np.arange(n), counts)
        hinge = np.concatenate(slots) if n else np.zeros(0, np.intp)
        set_slot = np.zeros((n, n_h), np.int32)
        active = np.zeros((n, n_h), bool)
        set_slot[body, hinge] = np.concatenate([b.hinge_set_slots() for b in bodies]) if n else 0
        active[body, hinge] = True
        nb = np.zeros((n, n_h, n_h), bool)
        pairs = [np.nonzero(own) for own in own_neighbours]  # each body's neighbouring hinges, in its own numbering
        if pairs:
            nb[np.repeat(np.arange(n), [len(i) for i, _ in pairs]),
               np.concatenate([s[i] for s, (i, _) in zip(slots, pairs)]),
               np.concatenate([s[j] for s, (_, j) in zip(slots, pairs)])] = True
        return set_slot, active, nb

    def _placed(self, body: Body, key: tuple | None = None) -> tuple[W.BodyArrays, list[int], tuple]:
        key = body.morphology_key() if key is None else key
        arrays = self.arrays(body, key)
        mapping = self.mapping(arrays.tree)
        if mapping is None:
            raise ValueError("body does not fit the current template; call fit() first")
        return arrays, mapping, key

    def written_model(self, body: Body, terrain: TerrainConfig | None = None):
        """The body written into the template on ``terrain`` (default: the simulator's):
        (MjModel, set_slot[H], active[H], neighbours[H,H]).  The model is the writer's own,
        overwritten by the next body on that terrain: read what you need off it first."""
        arrays, mapping, key = self._placed(body)
        terrain = self.terrain if terrain is None else terrain
        m = self.writer.write(arrays, mapping, terrain, self.parked_ridges(terrain))
        return (m, *self.controller_rows(body, mapping, W.neighbours(body, self.body_cfg.geometry, self.control.neighbour_distance, key)))

    def compiled_model(self, body: Body, terrain: TerrainConfig | None = None):
        """`written_model` through MJCF and MuJoCo's compiler (the oracle; ~100x slower):
        a model of its own."""
        terrain = self.terrain if terrain is None else terrain
        _, mapping, _ = self._placed(body)
        lay = layout(body, self.body_cfg.geometry)
        nodes = tmpl.template_nodes(self.template, lay, mapping)
        xml = build_xml(nodes, spawn_height(lay, terrain, self.fitness.spawn_clearance), self.body_cfg, terrain, self.physics,
                        self.parked_ridges(terrain))
        m = mujoco.MjModel.from_xml_string(xml)
        W.unify_static(m)
        return (m, *self.controller_rows(body, mapping, body.neighbour_matrix(self.control.neighbour_distance)))

    def body_rows(self, bodies: list[Body], terrain: TerrainConfig | None, fields: list[RowField], compiled: bool = False,
                  keys: list[tuple] | None = None, derive: bool = True):
        """The ``fields`` of the bodies (repeats allowed) written into the template, as one
        array [bodies, ...] each (``compiled``: through the compiler instead, the oracle), and
        their controller rows (set_slot, active, neighbours).  A repeated body is written
        once; a field no body changes (`writer.VARIABLE_FIELDS`) is read once and broadcast
        (read-only).  ``keys``: the bodies' morphology keys, if the caller has them.
        ``derive=False``: what `mj_setConst` derives (and the statistics) is left to the
        caller's device; those fields' rows are zeros."""
        terrain = self.terrain if terrain is None else terrain
        unique, order = distinct(bodies)
        n = len(unique)
        expand = (lambda a: a) if n == len(bodies) else (lambda a: a[order])  # noqa: E731  (bodies are distinct: as they are)
        if compiled:
            built = [self.compiled_model(b, terrain) for b in unique]
            columns = {f.key: expand(np.stack([f.read(m) for m, *_ in built])) for f in fields}
            controllers = [ctrl for _, *ctrl in built]
        else:
            key_of = {id(b): k for b, k in zip(bodies, keys)} if keys is not None else {}
            placed = [self._placed(b, key_of.get(id(b))) for b in unique]
            parked = self.parked_ridges(terrain)
            target = self.writer.model(terrain, parked)
            variable = [f for f in fields if f.field in W.VARIABLE_FIELDS]
            if not derive:  # nothing to derive here: every row from the written values, all bodies at once
                left = W.DERIVED_FIELDS + W.STATISTICS  # the caller's device derives these: zeros
                rows = W.BodyValues(n, self.writer.values([(a, mp) for a, mp, _ in placed], terrain, parked, np.float32), target.model)
                columns = {f.key: np.zeros((n,) + f.shape, f.dtype) if f.field in left else f.read_rows(rows) for f in variable}
            else:
                columns = {f.key: np.empty((n,) + f.shape, f.dtype) for f in variable}

                def reader(selected):
                    # A field copied as it is goes straight from the model's memory into its row.
                    copies = [(columns[f.key].reshape(n, -1), target.view(f.copy_of).reshape(-1)) for f in selected if f.copy_of]
                    transformed = [f for f in selected if not f.copy_of]

                    def read(k, m):
                        for rows, view in copies:
                            rows[k] = view
                        for f in transformed:
                            columns[f.key][k] = f.read(m)

                    return read

                late = [f for f in variable if f.field in W.STATISTICS]
                early = [f for f in variable if f.field not in W.STATISTICS]
                self.writer.write_many([(a, mp) for a, mp, _ in placed], terrain, parked, reader(early), reader(late) if late else None)
            columns = {k: expand(v) for k, v in columns.items()}
            for f in fields:
                if f.field not in W.VARIABLE_FIELDS:  # read once per template model (no body changes it)
                    if f.key not in target.template_wide:
                        target.template_wide[f.key] = f.read(target.model)
                    columns[f.key] = np.broadcast_to(target.template_wide[f.key], (len(bodies),) + f.shape)
            distance, geometry = self.control.neighbour_distance, self.body_cfg.geometry
            controllers = self.controller_rows_many(unique, [mp for _, mp, _ in placed], [W.neighbours(b, geometry, distance, key) for b, (_, _, key) in zip(unique, placed)])
            return columns, [expand(c) for c in controllers]
        return columns, [expand(np.stack([c[j] for c in controllers])) for j in range(3)]

    def stack(self, bodies: list[Body], context: list[Body] = (), verify: bool = False):
        """Stack bodies (repeats allowed) into one batch of ``batch_size`` (padded with body 0),
        growing the template first if needed.  ``verify`` also checks, per body, that the
        written rows equal the compiler's and the device model shares the template's structure."""
        if not bodies or len(bodies) > self.batch_size:
            raise ValueError(f"batch of {len(bodies)} bodies: allowed 1..{self.batch_size}")
        if self.fit(bodies, context):
            raise ValueError("some bodies do not fit the template and the template budget is spent")
        return self.device_batch([self.host_batch(bodies, verify=verify)], self.batch_size)

    def host_batch(self, bodies: list[Body], terrain: TerrainConfig | None = None, verify: bool = False, compiled: bool = False,
                   keys: list[tuple] | None = None):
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
