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
from typing import TYPE_CHECKING

import numpy as np

from mjxevo.body.grid import BRICK, CORE, FACE_DIRECTIONS
from mjxevo.config import ModuleGeometry

if TYPE_CHECKING:  # annotations only: genotype imports this module to check a body at rest
    from mjxevo.body.genotype import Body


@dataclass(frozen=True)
class GeomSpec:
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
class BodyLayout:
    clusters: list[Cluster]
    hinge_cells: np.ndarray  # [h, 3] grid cells of the hinges
    touch_pos: np.ndarray  # [h, 3] touch-site centre in its hinge cluster's frame
    bbox_min: np.ndarray  # world-frame (core at origin) bounding box at rest
    bbox_max: np.ndarray

    @property
    def n_hinges(self) -> int:
        return len(self.clusters) - 1


def layout(body: Body, geometry: ModuleGeometry) -> BodyLayout:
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
    return BodyLayout(
        clusters=clusters,
        hinge_cells=np.array(hinge_cells, dtype=int).reshape(-1, 3),
        touch_pos=np.array(touch_pos).reshape(-1, 3),
        bbox_min=lo,
        bbox_max=hi,
    )


def cached_layout(body: Body, geometry: ModuleGeometry, key: tuple | None = None) -> BodyLayout:
    """`layout`, computed once per morphology and kept with the body (`Body.derive`; ``key``:
    its `morphology_key`, if the caller has it): the layout made while validating a body
    serves its simulation too.  Callers never edit it."""
    return body.derive(("layout", geometry), lambda b: layout(b, geometry), key)


# Depth (m) above which two boxes of separate rigid parts count as interpenetrating at rest.
# Face-to-face neighbours touch at depth 0 (to rounding); real overlaps are millimetres to
# centimetres deep (a hinge is 0.0837 m from slot to slot, longer than a 0.0603 m grid cell).
OVERLAP_TOLERANCE = 1e-6


def colliding_clusters(lay: BodyLayout, i: int, j: int) -> bool:
    """Whether MuJoCo collides geoms of clusters i and j: never within one body (cluster), never
    between a body and its parent (MuJoCo's default parent filter), every other pair yes."""
    ci, cj = lay.clusters[i], lay.clusters[j]
    return i != j and ci.parent != j and cj.parent != i


def rest_overlaps(lay: BodyLayout, tolerance: float = OVERLAP_TOLERANCE) -> list[tuple[int, int, float]]:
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


def total_mass(lay: BodyLayout) -> float:
    return float(sum(geom.mass for c in lay.clusters for geom in c.geoms))


def rot_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (w, x, y, z), MuJoCo's convention."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=float).reshape(9))
    return q


__all__ = ["OVERLAP_TOLERANCE", "BodyLayout", "Cluster", "GeomSpec", "cached_layout", "colliding_clusters", "layout", "rest_overlaps", "rot_to_quat", "total_mass"]
