"""Physical layout of a body: its rigid clusters, their geoms, joints and touch sites.

Modules that move rigidly together (the core and the bricks hanging off it without a
hinge in between, or a hinge's moving link and the bricks after it) form one *cluster*,
which becomes one MuJoCo body.  Every hinge starts a new cluster whose frame sits at the
joint.  This keeps the kinematic tree (what MJX treats as static) as small as the body's
hinge tree: a body with h hinges has h + 1 MuJoCo bodies whatever its bricks.

Everything here is exact host-side NumPy; both MJCF export and the MJX template are
built from the same `BodyLayout`, so the two backends simulate identical geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Protocol

import mujoco
import numpy as np

from mjxevo.body.grid import BRICK, CHILD_ROTATION, CORE, FACE_DIRECTIONS, HINGE, IDENTITY_ROTATION, ROTATIONS
from mjxevo.config import ModuleGeometry


class PlacedBody(Protocol):
    """What a layout reads of a body: `mjxevo.body.genotype.Body` is one.  Named here, in the
    lower module, because genotype imports this one (to check a body at rest): an import of
    genotype, even for annotations, would make the two modules import each other."""

    def _placement(self) -> list[tuple]: ...

    def morphology_key(self) -> tuple: ...

    def derive(self, what: Any, compute: Callable[[Any], Any], key: tuple | None = None) -> Any: ...


class GeomSpec(NamedTuple):
    """One box of a cluster (immutable; a named tuple: a layout makes one per box, often)."""

    half_size: np.ndarray  # (3,)
    pos: np.ndarray  # in the cluster frame
    rot: np.ndarray  # 3x3, cluster frame
    mass: float
    module_index: int  # index into Body.placed()
    role: str  # core | brick | hinge_frame | servo1 | servo2


@dataclass
class Cluster:
    parent: int  # cluster index, -1 for the root (core) cluster
    pos: np.ndarray  # frame origin in the parent cluster's frame (joint position for hinges)
    rot: np.ndarray  # 3x3 frame rotation relative to the parent cluster
    world_pos: np.ndarray
    world_rot: np.ndarray
    hinge_index: int  # which hinge (DFS order) drives this cluster, -1 for the root
    geoms: list[GeomSpec] = field(default_factory=list)
    children: list[int] = field(default_factory=list)


@dataclass
class ModuleFrames:
    """Per module (the order of Body.placed()): its point (the core's and a brick's centre, a
    hinge's joint) and its cluster; per cluster its rotation (index into grid.ROTATIONS); and
    each module's index by path.  What placing one more module needs (`fits_beside`)."""

    point: list[np.ndarray]
    cluster: list[int]
    kind: list[str]
    rot: list[int]
    cluster_rot: list[int]
    index: dict[tuple[str, ...], int]


@dataclass
class BodyLayout:
    clusters: list[Cluster]
    hinge_cells: np.ndarray  # [h, 3] grid cells of the hinges
    touch_pos: np.ndarray  # [h, 3] touch-site centre in its hinge cluster's frame
    bbox_min: np.ndarray  # world-frame (core at origin) bounding box at rest
    bbox_max: np.ndarray
    # Every box at rest in the core frame, in the clusters' order: centre, half extents along
    # the axes (rotations are quarter turns), cluster, module (index into Body.placed()).
    box_centre: np.ndarray  # [G, 3]
    box_half: np.ndarray  # [G, 3]
    box_cluster: np.ndarray  # [G]
    box_module: np.ndarray  # [G]
    frames: ModuleFrames | None = None  # where a module added to the body would go (None: not kept)

    @property
    def n_hinges(self) -> int:
        return len(self.clusters) - 1


class _Tables:
    """What `layout` reads per grid rotation for one geometry, computed once with the very
    numpy expressions the layout used to evaluate per module and per box (so every value is
    the same to the bit): the rotation as floats, the offsets of a module's faces, slots and
    boxes along its axes, the boxes' half sizes, and a box's rotation in its cluster's frame.
    Shared arrays, read-only: layouts hand them out and nothing edits them in place."""

    def __init__(self, g: ModuleGeometry):
        def frozen(a: np.ndarray) -> np.ndarray:
            a.setflags(write=False)
            return a

        unit_x = np.array([1.0, 0.0, 0.0])
        self.rot = list(_ROTATION_STACK)  # read-only rows of the stack
        self.rot_t = [r.T for r in self.rot]  # what `cluster.world_rot.T` was (a transposed view)
        ex = [r @ unit_x for r in self.rot]
        # (kind, rotation, face) -> where that face's slot lies from the module's centre
        self.face = {
            (kind, i, face): frozen((self.rot[i] @ d) * dist)
            for kind, dist in ((CORE, g.core_face_distance), (BRICK, g.brick_face_distance))
            for i in range(len(ROTATIONS)) for face, d in FACE_DIRECTIONS.items()
        }
        self.next_slot = [frozen(r @ np.array([g.hinge_next_slot_offset, 0.0, 0.0])) for r in self.rot]
        along = {"brick": g.brick_face_distance, "frame": g.hinge_frame_offset, "joint": g.hinge_joint_offset,
                 "servo1": g.servo1_offset, "servo2": g.servo2_offset}
        self.along = {(name, i): frozen(e * d) for name, d in along.items() for i, e in enumerate(ex)}
        sizes = {"core": (g.core_size,) * 3, "brick": (g.brick_size,) * 3, "hinge_frame": g.hinge_frame_size,
                 "servo1": g.servo1_size, "servo2": g.servo2_size}
        self.half = {role: frozen(np.asarray(size, float) / 2) for role, size in sizes.items()}
        self.mass = {"core": g.core_mass, "brick": g.brick_mass, "hinge_frame": g.hinge_frame_mass,
                     "servo1": g.servo1_mass, "servo2": g.servo2_mass}
        self.touch = frozen(np.array([g.touch_offset, 0.0, 0.0]))
        self._local_rot: dict[tuple[int, int], np.ndarray] = {}
        self._world_half: dict[tuple[int, int, str], np.ndarray] = {}

    def local_rot(self, cluster_rot: int, rot: int) -> np.ndarray:
        """A box's rotation in its cluster's frame (`cluster.world_rot.T @ rot`)."""
        key = (cluster_rot, rot)
        hit = self._local_rot.get(key)
        if hit is None:
            hit = self._local_rot[key] = self.rot_t[cluster_rot] @ self.rot[rot]
            hit.setflags(write=False)
        return hit

    def world_half(self, cluster_rot: int, rot: int, role: str) -> np.ndarray:
        """A box's half extents along the core frame's axes at rest."""
        key = (cluster_rot, rot, role)
        hit = self._world_half.get(key)
        if hit is None:
            hit = self._world_half[key] = np.abs(self.rot[cluster_rot] @ self.local_rot(cluster_rot, rot)) @ self.half[role]
            hit.setflags(write=False)
        return hit


_TABLES: dict[ModuleGeometry, _Tables] = {}
_ROTATION_STACK = np.array([r.astype(float) for r in ROTATIONS])  # [24, 3, 3]
_ZERO, _EYE = np.zeros(3), np.eye(3)
for _shared in (_ROTATION_STACK, _ZERO, _EYE):
    _shared.setflags(write=False)


def _tables(geometry: ModuleGeometry) -> _Tables:
    t = _TABLES.get(geometry)
    if t is None:
        t = _TABLES[geometry] = _Tables(geometry)
    return t


def _module_boxes(t: _Tables, kind: str, rot: int, slot: np.ndarray):
    """A module attached at ``slot`` with rotation ``rot``: its point (a brick's centre, a
    hinge's joint) and its boxes as (position in the core frame, role), those fixed to the
    parent's cluster and those on a hinge's own moving link."""
    if kind == BRICK:
        point = slot + t.along[("brick", rot)]
        return point, [(point, "brick")], []
    joint = slot + t.along[("joint", rot)]
    return joint, [(slot + t.along[("frame", rot)], "hinge_frame")], [
        (joint + t.along[("servo1", rot)], "servo1"), (joint + t.along[("servo2", rot)], "servo2")]


def _slot(t: _Tables, kind: str, rot: int, point: np.ndarray, face: str) -> np.ndarray:
    """Where a child attaches at ``face`` of a module of ``kind`` and ``rot`` at ``point``."""
    return point + (t.next_slot[rot] if kind == HINGE else t.face[(kind, rot, face)])


def _frame_boxes(frame_rot: np.ndarray, frame_pos: np.ndarray, pos: np.ndarray):
    """Boxes at ``pos`` (core frame) in the frames (rotations [G, 3, 3], origins [G, 3]) of
    their clusters: their positions in those frames, and where the frames put them back (the
    boxes the simulation has at rest).  A rotation has one nonzero (+-1) per row, so each
    product is exact and these equal the per-box matrix products to the bit."""
    local_pos = np.einsum("gji,gj->gi", frame_rot, pos - frame_pos)
    return local_pos, frame_pos + np.einsum("gij,gj->gi", frame_rot, local_pos)


def layout(body: PlacedBody, geometry: ModuleGeometry) -> BodyLayout:
    """The clusters, boxes, joints and touch sites of ``body`` at rest (core at the origin).

    Every value is what the straightforward per-module construction gives, to the bit
    (tests/body/test_layout.py holds it to that construction): the rotations are exact
    quarter turns, so the only roundings are the sums along the tree, done here in the same
    order with the same operands; what depends on a rotation alone comes from `_Tables`."""
    t = _tables(geometry)
    placement = body._placement()
    n = len(placement)
    frames = ModuleFrames([None] * n, [0] * n, [p[0].type for p in placement], [p[3] for p in placement],  # type: ignore[list-item]
                          [IDENTITY_ROTATION], {})
    point, cluster_of, cluster_rot = frames.point, frames.cluster, frames.cluster_rot
    zero = _ZERO  # shared by the core's centre, box and cluster frame
    root = Cluster(-1, zero, _EYE, zero, _EYE, -1)
    clusters = [root]
    hinge_cells, touch_pos = [], []
    # The boxes, per cluster in the order it lists them: position in the core frame, rotation, role, module.
    boxes: list[list[tuple]] = [[]]
    for i, (m, path, cell, rot, parent, _) in enumerate(placement):
        frames.index[path] = i
        if parent < 0:
            point[i] = zero
            boxes[0].append((zero, rot, "core", i))
            continue
        pm = placement[parent]
        own, fixed, moving = _module_boxes(t, m.type, rot, _slot(t, pm[0].type, pm[3], point[parent], path[-1]))
        point[i], parent_cluster = own, cluster_of[parent]
        boxes[parent_cluster] += [(pos, rot, role, i) for pos, role in fixed]
        cluster_of[i] = parent_cluster
        if moving:  # a hinge: its moving link is a new cluster, its frame at the joint
            owner = clusters[parent_cluster]
            rel_pos = t.rot_t[cluster_rot[parent_cluster]] @ (own - owner.world_pos)
            ci = cluster_of[i] = len(clusters)
            clusters.append(Cluster(parent_cluster, rel_pos, t.local_rot(cluster_rot[parent_cluster], rot),
                                    own, t.rot[rot], len(hinge_cells)))
            cluster_rot.append(rot)
            owner.children.append(ci)
            boxes.append([(pos, rot, role, i) for pos, role in moving])
            hinge_cells.append(cell)
            touch_pos.append(t.touch)

    flat = [(ci,) + b for ci, bs in enumerate(boxes) for b in bs]
    box_cluster = np.array([b[0] for b in flat], np.intp)
    local_pos, centre = _frame_boxes(_ROTATION_STACK[np.array(cluster_rot, np.intp)[box_cluster]],
                                     np.array([c.world_pos for c in clusters])[box_cluster], np.array([b[1] for b in flat]))
    half = np.array([t.world_half(cluster_rot[ci], r, role) for ci, _, r, role, _ in flat])
    for (ci, _, r, role, mi), pos in zip(flat, local_pos):
        clusters[ci].geoms.append(GeomSpec(t.half[role], pos, t.local_rot(cluster_rot[ci], r), t.mass[role], mi, role))
    local_pos.setflags(write=False)  # the boxes' positions are rows of it
    return BodyLayout(
        clusters=clusters,
        hinge_cells=np.array(hinge_cells, dtype=int).reshape(-1, 3),
        touch_pos=np.array(touch_pos).reshape(-1, 3),
        bbox_min=(centre - half).min(axis=0),
        bbox_max=(centre + half).max(axis=0),
        box_centre=centre,
        box_half=half,
        box_cluster=box_cluster,
        box_module=np.array([b[4] for b in flat], np.intp),
        frames=frames,
    )


def cached_layout(body: PlacedBody, geometry: ModuleGeometry, key: tuple | None = None) -> BodyLayout:
    """`layout`, computed once per morphology and kept with the body (`Body.derive`; ``key``:
    its `morphology_key`, if the caller has it): the layout made while validating a body
    serves its simulation too.  Callers never edit it."""
    return body.derive(("layout", geometry), lambda b: layout(b, geometry), key)


def body_overlaps(body: PlacedBody, geometry: ModuleGeometry, key: tuple | None = None) -> list[tuple[int, int, float]]:
    """`rest_overlaps` of the body's `cached_layout`, itself kept with the body: the EA asks
    it of the same body when it prunes a child, tries adds on it, and checks the result."""
    key = body.morphology_key() if key is None else key
    return body.derive(("overlaps", geometry), lambda b: rest_overlaps(cached_layout(b, geometry, key)), key)


# Depth (m) above which two boxes of separate rigid parts count as interpenetrating at rest.
# Face-to-face neighbours touch at depth 0 (to rounding); real overlaps are millimetres to
# centimetres deep (a hinge is 0.0837 m from slot to slot, longer than a 0.0603 m grid cell).
OVERLAP_TOLERANCE = 1e-6


def colliding_clusters(lay: BodyLayout, i: int, j: int) -> bool:
    """Whether MuJoCo collides geoms of clusters i and j: never within one body (cluster), never
    between a body and its parent (MuJoCo's default parent filter), every other pair yes."""
    ci, cj = lay.clusters[i], lay.clusters[j]
    return i != j and ci.parent != j and cj.parent != i


_UPPER: dict[int, np.ndarray] = {}


def _upper(n: int) -> np.ndarray:
    """[n, n] True above the diagonal (each box pair once)."""
    hit = _UPPER.get(n)
    if hit is None:
        hit = _UPPER[n] = np.triu(np.ones((n, n), bool), k=1)
        hit.setflags(write=False)
    return hit


def rest_overlaps(lay: BodyLayout, tolerance: float = OVERLAP_TOLERANCE) -> list[tuple[int, int, float]]:
    """Module pairs (a < b, indices into Body.placed()) whose boxes interpenetrate at rest
    across colliding clusters, with the depth (m) of the deepest such box pair.

    At rest every box is axis-aligned in the core frame (rotations are quarter turns, joints
    at 0), so two boxes interpenetrate exactly when their extents overlap on all three axes;
    the depth is the smallest of the three overlaps (the translation that separates them).
    """
    centre, half = lay.box_centre, lay.box_half
    if not len(centre):
        return []
    # Per axis as [G, G] planes (a reduction over a last axis of 3 is numpy's slow case).
    c, h_ = centre.T, half.T
    depth = np.minimum.reduce([(h_[a][:, None] + h_[a][None, :]) - np.abs(c[a][:, None] - c[a][None, :]) for a in range(3)])
    g, h = np.nonzero((depth > tolerance) & _upper(len(centre)))
    if not len(g):
        return []
    worst: dict[tuple[int, int], float] = {}
    cluster, module = lay.box_cluster, lay.box_module
    for a, b in zip(g.tolist(), h.tolist()):
        if not colliding_clusters(lay, int(cluster[a]), int(cluster[b])):
            continue
        key = (min(int(module[a]), int(module[b])), max(int(module[a]), int(module[b])))
        worst[key] = max(worst.get(key, 0.0), float(depth[a, b]))
    return sorted((a, b, d) for (a, b), d in worst.items())


def fits_beside(lay: BodyLayout, geometry: ModuleGeometry, path: tuple[str, ...], face: str, module,
                tolerance: float = OVERLAP_TOLERANCE) -> bool:
    """Whether ``module`` (a brick or hinge, not yet in the body) attached at ``face`` of the
    module at ``path`` would interpenetrate none of the body's boxes at rest: what
    `rest_overlaps` of the body with it says of the pairs it is in, from the body's own
    layout (its boxes and frames do not move when a module is added), without laying the
    grown body out.  The pairs among the body's own boxes are not looked at: the caller
    knows the body's own overlaps.  The new boxes are placed with the operations `layout`
    uses, so their depths are the same numbers."""
    t, f = _tables(geometry), lay.frames
    p = f.index[path]
    rot = CHILD_ROTATION[f.rot[p], face, module.rotation % 4]
    joint, fixed, moving = _module_boxes(t, module.type, rot, _slot(t, f.kind[p], f.rot[p], f.point[p], face))
    c = f.cluster[p]
    frame_rot = _ROTATION_STACK[[f.cluster_rot[c]] * len(fixed) + [rot] * len(moving)]
    frame_pos = np.array([lay.clusters[c].world_pos] * len(fixed) + [joint] * len(moving))
    _, centre = _frame_boxes(frame_rot, frame_pos, np.array([b for b, _ in fixed + moving]))
    half = np.array([t.world_half(f.cluster_rot[c], rot, role) for _, role in fixed]
                    + [t.world_half(rot, rot, role) for _, role in moving])
    depth = ((half[:, None, :] + lay.box_half[None]) - np.abs(centre[:, None, :] - lay.box_centre[None])).min(axis=-1)
    # The clusters each new box collides with (`colliding_clusters`): a box fixed to cluster c
    # not its own, its parent's or its children's; a box of the new link (a child of c) every
    # cluster but c.
    other = lay.box_cluster
    parent = np.array([cl.parent for cl in lay.clusters], np.intp)[other]
    fixed_collides = (other != c) & (other != lay.clusters[c].parent) & (parent != c)
    collides = np.stack([fixed_collides] * len(fixed) + [other != c] * len(moving))
    return not bool(((depth > tolerance) & collides).any())


def total_mass(lay: BodyLayout) -> float:
    return float(sum(geom.mass for c in lay.clusters for geom in c.geoms))


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), MuJoCo's convention."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=float).reshape(9))
    return q


__all__ = ["OVERLAP_TOLERANCE", "BodyLayout", "Cluster", "GeomSpec", "ModuleFrames", "body_overlaps", "cached_layout", "colliding_clusters",
           "fits_beside", "layout", "rest_overlaps", "rot_to_quat", "total_mass"]
