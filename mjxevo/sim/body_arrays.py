"""A body's geometry as the template writer needs it, computed once per morphology.

Owns `BodyArrays`: a body's clusters and geoms as arrays (frames, box sizes and poses, each
cluster's summed mass, moment and inertia about its origin, the resting bounding box), read
off its kept layout and kept with the body (`Body.derive`), and the body's hinge neighbour
matrix kept the same way.  Independent of any template: `mjxevo.sim.writer` places these
arrays into a template's slots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.layout import cached_layout, rot_to_quat
from mjxevo.config import ModuleGeometry
from mjxevo.sim import template as tmpl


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


def _arrays(body: Body, geometry: ModuleGeometry, key: tuple | None = None) -> BodyArrays:
    lay = cached_layout(body, geometry, key)
    clusters = lay.clusters
    cluster, rank, half, pos, rot, quat, mass = [], [], [], [], [], [], []
    for ci, c in enumerate(clusters):
        for k, g in enumerate(c.geoms):
            cluster.append(ci)
            rank.append(k)
            half.append(g.half_size)
            pos.append(g.pos)
            rot.append(g.rot)
            quat.append(_quat(g.rot))
            mass.append(g.mass)
    touch = np.zeros((len(clusters), 3))
    for ci, c in enumerate(clusters):
        if c.hinge_index >= 0:
            touch[ci] = lay.touch_pos[c.hinge_index]
    cluster, half, pos, mass = np.array(cluster, np.intp), np.array(half), np.array(pos), np.array(mass)
    diag = box_inertia(half, mass)
    first = np.searchsorted(cluster, np.arange(len(clusters)))
    return BodyArrays(
        tree=tmpl.cluster_tree(lay),
        cluster_pos=np.array([c.pos for c in clusters], float),
        cluster_quat=np.array([_quat(c.rot) for c in clusters]),
        touch_pos=touch,
        geom_cluster=cluster,
        geom_rank=np.array(rank, np.intp),
        geom_half=half,
        geom_pos=pos,
        geom_quat=np.array(quat),
        geom_diag=diag,
        cluster_mass=np.add.reduceat(mass, first),
        cluster_moment=np.add.reduceat(mass[:, None] * pos, first),
        cluster_inertia=np.add.reduceat(origin_inertia(pos, np.array(rot), diag, mass), first),
        cluster_first_geom=first,
        bbox_min=np.asarray(lay.bbox_min, float),
        bbox_max=np.asarray(lay.bbox_max, float),
    )


def body_arrays(body: Body, geometry: ModuleGeometry, key: tuple | None = None) -> BodyArrays:
    """The body's `BodyArrays`, computed once per morphology and kept with the body."""
    key = body.morphology_key() if key is None else key
    return body.derive(("template arrays", geometry), lambda b: _arrays(b, geometry, key), key)


def neighbours(body: Body, geometry: ModuleGeometry, max_distance: int, key: tuple | None = None) -> np.ndarray:
    """`Body.neighbour_matrix`, from the hinge cells of the body's kept layout, and kept too."""

    key = body.morphology_key() if key is None else key

    def compute(b: Body) -> np.ndarray:
        cells = cached_layout(b, geometry, key).hinge_cells
        dist = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
        return (dist <= max_distance) & ~np.eye(len(cells), dtype=bool)

    return body.derive(("neighbours", geometry, max_distance), compute, key)


__all__ = ["BodyArrays", "body_arrays", "box_inertia", "neighbours", "origin_inertia"]
