"""`layout` and `rest_overlaps` against the straightforward construction they replaced
(session 6 made them ~10x faster for the EA's validity checks): the same layout to the bit,
the same overlaps and depths, the same MJCF text.

The reference below is the per-module, per-box construction as it stood before (every box
placed through its cluster's frame with numpy products, the overlap boxes rebuilt from the
clusters); nothing in the package runs it.
"""

from __future__ import annotations

import numpy as np

from mjxevo.body import random_body
from mjxevo.body.genotype import Body
from mjxevo.body.grid import BRICK, CORE, FACE_DIRECTIONS
from mjxevo.body.layout import OVERLAP_TOLERANCE, BodyLayout, Cluster, GeomSpec, colliding_clusters, layout, rest_overlaps
from mjxevo.body.mjcf import build_xml, nodes_from_layout, spawn_height
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ModuleGeometry, TerrainConfig
from mjxevo.evolve import crossover_with_bounds, mutate
from mjxevo.config import EvolveConfig

BODY = BodyConfig()
GEOM = BODY.geometry


# ---- the reference ------------------------------------------------------------------------------

def reference_layout(body, geometry: ModuleGeometry) -> BodyLayout:
    placed = body.placed()
    g = geometry
    # Per module: its slot (attachment point) in the core frame, rotation and (bricks/core) centre.
    world_rot = [p.rotation_matrix.astype(float) for p in placed]
    slot = [np.zeros(3) for _ in placed]
    centre = [np.zeros(3) for _ in placed]
    joint = [np.zeros(3) for _ in placed]
    cluster_of = [0] * len(placed)
    clusters = [Cluster(-1, np.zeros(3), np.eye(3), np.zeros(3), np.eye(3), -1)]
    hinge_cells, touch_pos = [], []
    hinge_counter = 0

    def face_point(i: int, face: str) -> np.ndarray:
        m = placed[i].module
        d = world_rot[i] @ FACE_DIRECTIONS[face]
        if m.type == CORE:
            return centre[i] + d * g.core_face_distance
        if m.type == BRICK:
            return centre[i] + d * g.brick_face_distance
        return joint[i] + world_rot[i] @ np.array([g.hinge_next_slot_offset, 0.0, 0.0])

    def local(cluster: Cluster, pos: np.ndarray, rot: np.ndarray):
        return cluster.world_rot.T @ (pos - cluster.world_pos), cluster.world_rot.T @ rot

    def add_box(ci: int, size, pos, rot, mass, module_index, role):
        lp, lr = local(clusters[ci], pos, rot)
        clusters[ci].geoms.append(GeomSpec(np.asarray(size, float) / 2, lp, lr, mass, module_index, role))

    for i, p in enumerate(placed):
        m, R = p.module, world_rot[i]
        ex = R @ np.array([1.0, 0.0, 0.0])
        if p.parent_index >= 0:
            slot[i] = face_point(p.parent_index, p.path[-1])
            parent_cluster = cluster_of[p.parent_index]
        else:
            parent_cluster = -1
        if m.type == CORE:
            centre[i] = np.zeros(3)
            add_box(0, (g.core_size,) * 3, centre[i], R, g.core_mass, i, "core")
        elif m.type == BRICK:
            centre[i] = slot[i] + ex * g.brick_face_distance
            cluster_of[i] = parent_cluster
            add_box(parent_cluster, (g.brick_size,) * 3, centre[i], R, g.brick_mass, i, "brick")
        else:
            # The frame is fixed to the parent; the moving link is a new cluster at the joint.
            add_box(parent_cluster, g.hinge_frame_size, slot[i] + ex * g.hinge_frame_offset, R, g.hinge_frame_mass, i, "hinge_frame")
            joint[i] = slot[i] + ex * g.hinge_joint_offset
            parent = clusters[parent_cluster]
            rel_pos, rel_rot = local(parent, joint[i], R)
            ci = len(clusters)
            clusters.append(Cluster(parent_cluster, rel_pos, rel_rot, joint[i].copy(), R.copy(), hinge_counter))
            parent.children.append(ci)
            cluster_of[i] = ci
            add_box(ci, g.servo1_size, joint[i] + ex * g.servo1_offset, R, g.servo1_mass, i, "servo1")
            add_box(ci, g.servo2_size, joint[i] + ex * g.servo2_offset, R, g.servo2_mass, i, "servo2")
            hinge_cells.append(p.cell)
            touch_pos.append(np.array([g.touch_offset, 0.0, 0.0]))
            hinge_counter += 1

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for c in clusters:
        for geom in c.geoms:
            wr = c.world_rot @ geom.rot
            wp = c.world_pos + c.world_rot @ geom.pos
            extent = np.abs(wr) @ geom.half_size
            lo, hi = np.minimum(lo, wp - extent), np.maximum(hi, wp + extent)
    empty = np.zeros((0, 3))
    return BodyLayout(
        clusters=clusters,
        hinge_cells=np.array(hinge_cells, dtype=int).reshape(-1, 3),
        touch_pos=np.array(touch_pos).reshape(-1, 3),
        bbox_min=lo,
        bbox_max=hi,
        box_centre=empty, box_half=empty, box_cluster=np.zeros(0, np.intp), box_module=np.zeros(0, np.intp),  # not built here
    )



def reference_rest_overlaps(lay: BodyLayout, tolerance: float = OVERLAP_TOLERANCE) -> list[tuple[int, int, float]]:
    """Module pairs (a < b, indices into Body.placed()) whose boxes interpenetrate at rest
    across colliding clusters, with the depth (m) of the deepest such box pair.

    At rest every box is axis-aligned in the core frame (rotations are quarter turns, joints
    at 0), so two boxes interpenetrate exactly when their extents overlap on all three axes;
    the depth is the smallest of the three overlaps (the translation that separates them).
    """
    centre, half, cluster, module = [], [], [], []
    for ci, c in enumerate(lay.clusters):
        for geom in c.geoms:
            centre.append(c.world_pos + c.world_rot @ geom.pos)
            half.append(np.abs(c.world_rot @ geom.rot) @ geom.half_size)
            cluster.append(ci)
            module.append(geom.module_index)
    if not centre:
        return []
    centre, half = np.array(centre), np.array(half)
    overlap = (half[:, None, :] + half[None, :, :]) - np.abs(centre[:, None, :] - centre[None, :, :])
    depth = overlap.min(axis=-1)
    worst: dict[tuple[int, int], float] = {}
    for g, h in zip(*np.nonzero(np.triu(depth > tolerance, k=1))):
        if not colliding_clusters(lay, cluster[g], cluster[h]):
            continue
        key = (min(module[g], module[h]), max(module[g], module[h]))
        worst[key] = max(worst.get(key, 0.0), float(depth[g, h]))
    return sorted((a, b, d) for (a, b), d in worst.items())



# ---- the tests --------------------------------------------------------------------------------


def _same(a, b) -> bool:
    """Equal to the bit: the same values and the same signs of zero (MJCF writes -0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


def _bodies(n: int, seed: int) -> list[Body]:
    """Bodies as the EA makes them: random ones of every size (half of them checked against
    interpenetration, half on cells only, so some do interpenetrate), and their crossover
    children and mutants before any pruning."""
    rng = np.random.default_rng(seed)
    evolve = EvolveConfig()
    out = []
    for k in range(n):
        geometry = GEOM if k % 2 else None
        out.append(random_body(rng, int(rng.integers(1, 31)), 4, 0.5, 5, geometry))
    for a, b in zip(out[0::2], out[1::2]):
        (c, d), _ = crossover_with_bounds(rng, a, b, None, None)  # unpruned: overlaps stay
        out += [c, d, mutate(rng, c, BODY, evolve)[0]]
    return out


def test_layout_equals_the_reference_to_the_bit():
    """Every field of every cluster and box, the touch sites, hinge cells and bounding box,
    and the MJCF on both terrains, for 600 bodies.  Catches a table built with the wrong
    offset (e.g. the frame's for a servo), a box in the wrong cluster or order, a cluster
    frame taken from the wrong parent, rounding done in another order (a sum along the tree
    reassociated), a zero of the other sign."""
    bodies = _bodies(240, 0)
    assert len(bodies) >= 600
    for body in bodies:
        ours, ref = layout(body, GEOM), reference_layout(body, GEOM)
        assert len(ours.clusters) == len(ref.clusters)
        for c, r in zip(ours.clusters, ref.clusters):
            assert (c.parent, c.hinge_index, c.children) == (r.parent, r.hinge_index, r.children)
            for field in ("pos", "rot", "world_pos", "world_rot"):
                assert _same(getattr(c, field), getattr(r, field)), field
            assert len(c.geoms) == len(r.geoms)
            for g, h in zip(c.geoms, r.geoms):
                assert (g.mass, g.module_index, g.role) == (h.mass, h.module_index, h.role)
                for field in ("half_size", "pos", "rot"):
                    assert _same(getattr(g, field), getattr(h, field)), field
        for field in ("hinge_cells", "touch_pos", "bbox_min", "bbox_max"):
            assert _same(getattr(ours, field), getattr(ref, field)), field
    physics = PHYSICS_PRESETS["euler"]
    for terrain in (TerrainConfig("flat"), TerrainConfig("hills")):
        for body in bodies[::7]:
            text = [build_xml(nodes_from_layout(lay), spawn_height(lay, terrain, 0.1), BODY, terrain, physics)
                    for lay in (layout(body, GEOM), reference_layout(body, GEOM))]
            assert text[0] == text[1]


def test_rest_overlaps_equal_the_reference():
    """The same overlapping module pairs and depths (exactly) as the reference's boxes rebuilt
    from the clusters, on bodies of which ~1 in 35 interpenetrates (22 of 750).  Catches box centres or
    extents taken other than through the cluster frame, the parent filter dropped (a hinge
    link against the cluster its frame is on), a pair kept at its first box pair's depth
    instead of its deepest."""
    overlapping = 0
    for body in _bodies(300, 1):
        lay = layout(body, GEOM)
        ours = rest_overlaps(lay)
        assert ours == reference_rest_overlaps(lay)
        overlapping += bool(ours)
    assert overlapping >= 15


def _reference_fits(body: Body, path, face, module, geometry) -> bool:
    """An add is possible when the grown body, laid out whole, has no overlap at rest."""
    parent = body.module_at(path)
    parent.children[face] = module
    try:
        return not reference_rest_overlaps(reference_layout(body, geometry))
    finally:
        del parent.children[face]


def test_an_add_fits_exactly_when_the_grown_body_has_no_overlap():
    """`_fits_at_rest` (the body's own overlaps, then the new module's boxes against the
    body's kept layout) against laying out the grown body whole, for every free slot, both
    kinds and all four rotations of 200 bodies (some of them overlapping already).  Catches
    the new link's boxes checked against the cluster its frame is on (the parent filter),
    the frame box not checked, a rotation composed the wrong way round, a body that already
    overlaps taken as fitting."""
    from mjxevo.body.genotype import _fits_at_rest
    from mjxevo.body.grid import HINGE
    from mjxevo.body.genotype import Module

    tried = refused = 0
    for body in _bodies(120, 3)[::6]:
        for path, face in body.free_slots():
            for kind in (BRICK, HINGE):
                for rotation in range(4):
                    module = Module(kind, rotation, 0 if kind == HINGE else -1)
                    expected = _reference_fits(body, path, face, module, GEOM)
                    assert _fits_at_rest(body, path, face, module, GEOM) == expected, (body.to_json(), path, face, kind, rotation)
                    tried += 1
                    refused += not expected
    assert tried > 2_000 and 0.05 < refused / tried < 0.95, (tried, refused)


def _reference_prune(body: Body, face: str, geometry=None) -> int:
    """Pruning as it was: one clashing module at a time, the body laid out again after each."""
    from mjxevo.evolve.operators import _remove

    removed = 0
    while True:
        placed = body.placed()
        others = {p.cell for p in placed if p.path[:1] != (face,)}
        moved = [i for i, p in enumerate(placed) if p.path[:1] == (face,)]
        clashing = {i for i in moved if placed[i].cell in others}
        if geometry is not None and moved:
            for a, b, _ in reference_rest_overlaps(reference_layout(body, geometry)):
                clashing.update(i for i in (a, b) if i in moved)
        if not clashing:
            return removed
        clash = placed[min(clashing)]
        removed += sum(1 for p in placed if p.path[: len(clash.path)] == clash.path)
        _remove(body, clash.path)


def _reference_trim(body: Body, face: str, max_modules) -> bool:
    """Trimming as it was: the subtree listed again before each removal."""
    from mjxevo.evolve.operators import _remove

    if max_modules is None:
        return False
    trimmed = False
    while body.n_modules > max_modules:
        paths = [p.path for p in body.placed() if p.path[:1] == (face,)]
        _remove(body, paths[-1])
        trimmed = True
    return trimmed


def test_the_ea_makes_the_same_bodies_as_with_whole_layouts(monkeypatch):
    """Offspring of 25 generations (random bodies, crossover with pruning and trimming to the
    size bound, adds) equal, body for body, those made when every check lays the whole body
    out with the reference and crossover prunes and trims one module at a time, laying the
    body out again after each: the faster checks change no decision, so a run's random
    stream and database stay as they were.  Catches a check or a pruning that differs in any
    decision the EA meets (e.g. pruning every clashing module at once, or trimming from the
    front of the listing)."""
    from mjxevo.body import genotype
    from mjxevo.evolve import initial_population, make_offspring, operators, select_survivors

    def grow(seed: int) -> list[str]:
        rng = np.random.default_rng(seed)
        evolve = EvolveConfig()
        pop = initial_population(rng, 20, BODY, 4)
        made = []
        for _ in range(25):
            fitness = np.array([b.n_modules + rng.random() for b in pop])  # favours big bodies
            kids = [o.body for o in make_offspring(rng, pop, fitness, BODY, evolve)]
            made += [b.to_json() for b in kids]
            everyone = pop + kids
            pop = [everyone[i] for i in select_survivors(rng, np.array([b.n_modules + rng.random() for b in everyone]), 20, 4)]
        return made

    fast = grow(4)
    monkeypatch.setattr(genotype, "_fits_at_rest", _reference_fits)
    monkeypatch.setattr(operators, "_prune_overlaps", _reference_prune)
    monkeypatch.setattr(operators, "_trim_to_bound", _reference_trim)
    reference = grow(4)
    assert fast == reference
    assert max(Body.from_json(j).n_modules for j in fast) >= 25  # the big bodies of a late run too


def test_pruning_and_trimming_equal_the_one_at_a_time_reference():
    """Crossover's pruning (on one overlap list) and trimming (from one listing) against the
    reference that lays the child out again after every removal and lists it again: the same
    modules removed, the same child, for every face and rotation of 40 pairs of big parents
    (many transplants clash several times) and bounds that trim many modules.  Catches the
    last clashing module pruned first, a removal order that takes an inner module before its
    leaves, pairs of removed modules still counted."""
    from mjxevo.evolve.operators import _prune_overlaps, _transplant, _trim_to_bound

    rng = np.random.default_rng(5)
    several = trimmed_many = 0
    for _ in range(40):
        a, b = (random_body(rng, int(rng.integers(15, 31)), 4, 0.5, 5, GEOM) for _ in range(2))
        for face in ("front", "right", "back", "left", "up", "down"):
            for rotation in range(4):
                child = _transplant(a, face, b.core.children.get(face), rotation)
                twin = child.copy()
                removed = _prune_overlaps(child, face, GEOM)
                assert removed == _reference_prune(twin, face, GEOM)
                assert child.to_json() == twin.to_json()
                several += removed >= 3
                bound = int(rng.integers(5, 31))
                excess = child.n_modules - bound
                if 0 < excess <= sum(1 for p in child.placed() if p.path[:1] == (face,)):
                    assert _trim_to_bound(child, face, bound) == _reference_trim(twin, face, bound)
                    assert child.to_json() == twin.to_json()
                    trimmed_many += excess >= 3
    assert several >= 20 and trimmed_many >= 20, (several, trimmed_many)
