"""A body's geometry as the template writer needs it, computed once per morphology.

Owns `BodyArrays`: a body's clusters and geoms as arrays (frames, box sizes and poses, each
cluster's summed mass, moment and inertia about its origin, the resting bounding box), read
off its kept layout and kept with the body (`Body.derive`), and the body's hinge neighbour
matrix kept the same way.  Independent of any template: `mjxevo.sim.templates.writer` places these
arrays into a template's slots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.layout import cached_layout, rot_to_quat
from mjxevo.config import ModuleGeometry
from mjxevo.sim.templates import template as tmpl


@dataclass(frozen=True, eq=False)
class BodyArrays:
    """A body's geometry as the template writer needs it, independent of any template."""

    tree: tmpl.ClusterTree  # what a template must host (`template.embed`)
    cluster_pos: np.ndarray  # [C, 3] frame origin in the parent cluster's frame
    cluster_quat: np.ndarray  # [C, 4]
    touch_pos: np.ndarray  # [C, 3] touch-site position of a hinge cluster (0 for the root)
    geom_cluster: np.ndarray  # [n] cluster of each geom (clusters in order, geoms in order)
    geom_rank: np.ndarray  # [n] index of the geom within its cluster
    geom_half: np.ndarray  # [n, 3] half sizes
    geom_pos: np.ndarray  # [n, 3] in the cluster frame
    geom_quat: np.ndarray  # [n, 4]
    geom_diag: np.ndarray  # [n, 3] a box's principal inertia in its own frame
    # Each cluster's geoms summed (about the cluster's origin, in its frame): what its
    # inertial frame is computed from, together with the template's parked slots.
    cluster_mass: np.ndarray  # [C]
    cluster_moment: np.ndarray  # [C, 3] sum of mass * position
    cluster_inertia: np.ndarray  # [C, 3, 3] sum of R diag R^T + mass (|p|^2 I - p p^T)
    cluster_first_geom: np.ndarray  # [C] the cluster's first geom (a one-slot node takes its frame)
    bbox_min: np.ndarray  # world-frame box at rest (core at the origin): the spawn height
    bbox_max: np.ndarray


_QUATS: dict[bytes, np.ndarray] = {}  # quarter-turn rotation -> quaternion (24 of them)


def _quat(rot: np.ndarray) -> np.ndarray:
    key = rot.tobytes()  # exact small integers: the same rotation, the same bytes (up to -0.0)
    q = _QUATS.get(key)
    if q is None:
        q = _QUATS[key] = rot_to_quat(rot)
    return q


def box_inertia(half: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """[n, 3] principal inertia of boxes (half sizes [n, 3]) in their own frames, as MuJoCo's
    compiler computes it (`mjCGeom::SetInertia`)."""
    sq = half * half
    return mass[:, None] * np.stack([sq[:, 1] + sq[:, 2], sq[:, 0] + sq[:, 2], sq[:, 0] + sq[:, 1]], -1) / 3


def origin_inertia(pos: np.ndarray, rot: np.ndarray, diag: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """[n, 3, 3] inertia of boxes about their body's origin, in the body frame."""
    return np.einsum("nij,nj,nkj->nik", rot, diag, rot) + mass[:, None, None] * (
        (pos * pos).sum(1)[:, None, None] * np.eye(3) - pos[:, :, None] * pos[:, None, :])


_NO_TOUCH = np.zeros(3)


def _arrays_many(layouts: list) -> list[BodyArrays]:
    """The `BodyArrays` of several layouts, computed together: one pass of Python over their
    geoms, then numpy once over all of them (per body, numpy's per-call cost was most of it),
    each body's arrays a slice of the whole."""
    half, pos, rot, mass, cluster, rank, quat = [], [], [], [], [], [], []
    cluster_pos, cluster_quat, touch, n_geoms, n_clusters = [], [], [], [], []
    base = 0  # clusters of the layouts before
    for lay in layouts:
        first_geom = len(mass)
        for ci, c in enumerate(lay.clusters):
            for k, g in enumerate(c.geoms):
                half.append(g.half_size)
                pos.append(g.pos)
                rot.append(g.rot)
                mass.append(g.mass)
                cluster.append(base + ci)
                rank.append(k)
                quat.append(_quat(g.rot))
            cluster_pos.append(c.pos)
            cluster_quat.append(_quat(c.rot))
            touch.append(lay.touch_pos[c.hinge_index] if c.hinge_index >= 0 else _NO_TOUCH)
        n_geoms.append(len(mass) - first_geom)
        n_clusters.append(len(lay.clusters))
        base += len(lay.clusters)
    half, pos, rot, mass = np.array(half), np.array(pos), np.array(rot), np.array(mass)
    cluster = np.array(cluster, np.intp)
    diag = box_inertia(half, mass)
    first = np.searchsorted(cluster, np.arange(base))  # every cluster holds a geom (its module's box)
    cluster_mass = np.add.reduceat(mass, first)
    cluster_moment = np.add.reduceat(mass[:, None] * pos, first)
    cluster_inertia = np.add.reduceat(origin_inertia(pos, rot, diag, mass), first)
    rank, quat = np.array(rank, np.intp), np.array(quat)
    cluster_pos, cluster_quat, touch = np.array(cluster_pos, float), np.array(cluster_quat), np.array(touch)
    out, g0, c0 = [], 0, 0
    for lay, n, c in zip(layouts, n_geoms, n_clusters):
        gs, cs = slice(g0, g0 + n), slice(c0, c0 + c)
        out.append(BodyArrays(
            tree=tmpl.cluster_tree(lay),
            cluster_pos=cluster_pos[cs],
            cluster_quat=cluster_quat[cs],
            touch_pos=touch[cs],
            geom_cluster=cluster[gs] - c0,
            geom_rank=rank[gs],
            geom_half=half[gs],
            geom_pos=pos[gs],
            geom_quat=quat[gs],
            geom_diag=diag[gs],
            cluster_mass=cluster_mass[cs],
            cluster_moment=cluster_moment[cs],
            cluster_inertia=cluster_inertia[cs],
            cluster_first_geom=first[cs] - g0,
            bbox_min=np.asarray(lay.bbox_min, float),
            bbox_max=np.asarray(lay.bbox_max, float),
        ))
        g0, c0 = g0 + n, c0 + c
    return out


_WHAT = "template arrays"


def body_arrays(body: Body, geometry: ModuleGeometry, key: tuple | None = None) -> BodyArrays:
    """The body's `BodyArrays`, computed once per morphology and kept with the body."""
    return body_arrays_many([body], geometry, None if key is None else [key])[0]


def body_arrays_many(bodies: list[Body], geometry: ModuleGeometry, keys: list[tuple] | None = None) -> list[BodyArrays]:
    """`body_arrays` of each body; those not kept yet are computed together (`_arrays_many`)
    and kept with their bodies."""
    keys = [b.morphology_key() for b in bodies] if keys is None else keys
    what = (_WHAT, geometry)
    out = [b.kept(what, k) for b, k in zip(bodies, keys)]
    missing = [i for i, a in enumerate(out) if a is None]
    if missing:
        fresh = _arrays_many([cached_layout(bodies[i], geometry, keys[i]) for i in missing])
        for i, arrays in zip(missing, fresh):
            out[i] = bodies[i].keep(what, keys[i], arrays)
    return out


def neighbours(body: Body, geometry: ModuleGeometry, max_distance: int, key: tuple | None = None) -> np.ndarray:
    """`Body.neighbour_matrix`, from the hinge cells of the body's kept layout, and kept too."""

    key = body.morphology_key() if key is None else key

    def compute(b: Body) -> np.ndarray:
        cells = cached_layout(b, geometry, key).hinge_cells
        dist = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
        return (dist <= max_distance) & ~np.eye(len(cells), dtype=bool)

    return body.derive(("neighbours", geometry, max_distance), compute, key)


__all__ = ["BodyArrays", "body_arrays", "body_arrays_many", "box_inertia", "neighbours", "origin_inertia"]
