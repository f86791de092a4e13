"""MJX's collision pairs, enumerated with numpy, and a switch that makes MJX use them.

Why: MJX finds the geom pairs it collides (`collision_driver.geom_pairs`) and groups them by
collision function (`_geom_groups`) in Python loops over every pair of geoms, and does so in
`put_model`, in `make_data` and again whenever a rollout is traced.  A template of 263 geoms
has ~46,000 candidate pairs: 2.3 s in put_model and 1.5 s in make_data on one core, most of an
MJX template growth (issue 19), plus 1.5 s in every trace.  The rules are simple set
operations over the model's arrays, so here they run vectorised (~1,000x fewer Python steps),
yielding the same pairs, in the same order, and the same groups.

`geom_pairs` and `geom_groups` are drop-ins for MJX's own (and `validation_pairs` for
`put_model`'s checks); `numpy_collision_pairs()` swaps them in for its block (as `mjxevo.linalg.plain_cholesky_in_jax_scipy` does for the Cholesky
factorisations).  Models this module does not cover (explicit <pair> elements, heightfields
whose grid bounds are traced) go to MJX's own functions.  tests/sim/test_collision_pairs.py
compares both with MJX's on the template models, with and without self-collision.
"""

from __future__ import annotations

import contextlib
import threading

import mujoco
import numpy as np
from mujoco.mjx._src import collision_driver

_MJX_GEOM_PAIRS = collision_driver.geom_pairs
_MJX_GEOM_GROUPS = collision_driver._geom_groups
PLANE, HFIELD = int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD)
FILTERPARENT = int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)


_CACHE: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}  # structure -> pairs (put_model, make_data and traces of one template)


def _pair_arrays(m) -> tuple[np.ndarray, np.ndarray] | None:
    """(geom1, geom2) of every automatic pair MJX collides, in MJX's order; None where this
    module does not cover the model (explicit pairs).  Kept for the last few structures
    (what the pairs depend on, as bytes)."""
    if m.npair:
        return None
    key = b"|".join(np.ascontiguousarray(np.asarray(a)).tobytes() for a in (
        m.geom_contype, m.geom_conaffinity, m.geom_type, m.body_weldid, m.body_parentid, m.body_geomadr, m.body_geomnum,
        np.asarray(m.exclude_signature if m.nexclude else ()), np.int64(m.opt.disableflags & FILTERPARENT)))
    if key not in _CACHE:
        if len(_CACHE) >= 8:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = _enumerated(m)
    return _CACHE[key]


def _enumerated(m) -> tuple[np.ndarray, np.ndarray]:
    """`_pair_arrays`, computed."""
    contype, conaffinity = np.asarray(m.geom_contype), np.asarray(m.geom_conaffinity)
    geom_type = np.asarray(m.geom_type).astype(np.int64)
    weld, parent = np.asarray(m.body_weldid), np.asarray(m.body_parentid)
    start, count = np.asarray(m.body_geomadr), np.asarray(m.body_geomnum)
    # Colliding geoms, each with its body, in MJX's loop order: body by body, geom by geom.
    body_of = np.repeat(np.arange(m.nbody), count)
    geoms = np.concatenate([np.arange(s, s + c) for s, c in zip(start, count)]) if m.ngeom else np.zeros(0, np.int64)
    keep = (contype[geoms] | conaffinity[geoms]) != 0
    geoms, body_of = geoms[keep], body_of[keep]
    # Every pair of them in different bodies, ordered as MJX's loops visit them: (body 1,
    # body 2, geom 1, geom 2) with body 1 < body 2 (a body never collides with itself).
    a, b = np.triu_indices(len(geoms), 1)
    a, b = a[body_of[a] != body_of[b]], b[body_of[a] != body_of[b]]
    swap = body_of[a] > body_of[b]
    a, b = np.where(swap, b, a), np.where(swap, a, b)
    order = np.lexsort((geoms[b], geoms[a], body_of[b], body_of[a]))
    a, b = a[order], b[order]
    b1, b2 = body_of[a], body_of[b]
    g1, g2 = geoms[a], geoms[b]
    # Body rules: excluded body pairs, bodies welded together, parent and child.
    w1, w2 = weld[b1], weld[b2]
    ok = w1 != w2
    if m.nexclude:
        ok &= ~np.isin((b1.astype(np.int64) << 16) + b2, np.asarray(m.exclude_signature, np.int64))
    if not m.opt.disableflags & FILTERPARENT:
        ok &= ~((w1 != 0) & (w2 != 0) & ((w1 == weld[parent[w2]]) | (w2 == weld[parent[w1]])))
    # Geom rules: ordered by type (the collision function's argument order), no plane-plane
    # or plane-heightfield pairs, contype and conaffinity must share a bit.
    t1, t2 = geom_type[g1], geom_type[g2]
    flip = t1 > t2
    g1, g2, t1, t2 = np.where(flip, g2, g1), np.where(flip, g1, g2), np.where(flip, t2, t1), np.where(flip, t1, t2)
    ok &= ~((t1 == PLANE) & ((t2 == PLANE) | (t2 == HFIELD)))
    ok &= ((contype[g1] & conaffinity[g2]) | (contype[g2] & conaffinity[g1])) != 0
    return g1[ok], g2[ok]


def geom_pairs(m):
    """Drop-in for MJX's `collision_driver.geom_pairs`: yields (geom1, geom2, pair index)."""
    pairs = _pair_arrays(m)
    if pairs is None:
        yield from _MJX_GEOM_PAIRS(m)
        return
    for g1, g2 in zip(pairs[0].tolist(), pairs[1].tolist()):
        yield g1, g2, -1


def validation_pairs(m):
    """What `put_model` needs of `geom_pairs`: it walks the pairs only to check that MJX has
    a collision function for every pair of geom types, that mesh and heightfield pairs have
    no margin, and to collect the mesh geoms in pairs.  So it gets every pair with a mesh or
    a heightfield, and of the rest the first of each pair of types (same checks, same first
    failure, same mesh set; tests/sim/test_collision_pairs.py: the same Model)."""
    pairs = _pair_arrays(m)
    if pairs is None:
        yield from _MJX_GEOM_PAIRS(m)
        return
    g1, g2 = pairs
    geom_type = np.asarray(m.geom_type).astype(np.int64)
    t1, t2 = geom_type[g1], geom_type[g2]
    special = np.isin(t1, _NO_MARGIN) | np.isin(t2, _NO_MARGIN)
    _, first = np.unique(t1 * 1000 + t2, return_index=True)
    keep = special.copy()
    keep[first] = True
    for a, b in zip(g1[keep].tolist(), g2[keep].tolist()):
        yield a, b, -1


_NO_MARGIN = (int(mujoco.mjtGeom.mjGEOM_MESH), HFIELD)


def geom_groups(m):
    """Drop-in for MJX's `collision_driver._geom_groups`: the pairs grouped by collision
    function key (geom types, data ids, condim; for heightfields their subgrid), in order of
    first appearance, each group's pairs in pair order."""
    pairs = _pair_arrays(m)
    geom_type = np.asarray(m.geom_type)
    if pairs is None or (HFIELD in geom_type.tolist() and not _concrete_hfield_bounds(m)):
        return _MJX_GEOM_GROUPS(m)
    g1, g2 = pairs
    dataid, priority, condim = np.asarray(m.geom_dataid), np.asarray(m.geom_priority), np.asarray(m.geom_condim)
    dim = np.where(priority[g1] > priority[g2], condim[g1], np.where(priority[g1] < priority[g2], condim[g2], np.maximum(condim[g1], condim[g2])))
    xbound = np.full(len(g1), -1)
    ybound = np.full(len(g1), -1)
    hfield = geom_type[g1] == HFIELD
    if hfield.any():
        rbound = np.asarray(m._impl.geom_rbound_hfield if hasattr(m, "_impl") else m.geom_rbound)
        data = dataid[g1[hfield]]
        nrow, ncol = np.asarray(m.hfield_nrow)[data], np.asarray(m.hfield_ncol)[data]
        size = np.asarray(m.hfield_size)[data]
        xtick, ytick = 2 * size[:, 0] / (ncol - 1), 2 * size[:, 1] / (nrow - 1)
        xbound[hfield] = np.minimum(np.ceil(2 * rbound[g2[hfield]] / xtick).astype(int) + 1, ncol)
        ybound[hfield] = np.minimum(np.ceil(2 * rbound[g2[hfield]] / ytick).astype(int) + 1, nrow)
    keys = np.stack([geom_type[g1], geom_type[g2], dataid[g1], dataid[g2], dim, xbound, ybound], 1).astype(np.int64)
    keys -= keys.min(0)
    spans = keys.max(0) + 1
    if np.prod(spans.astype(float)) < 2.0**62:  # each key as one integer: a 1-d unique, ~10x faster
        _, first, group = np.unique(np.ravel_multi_index(keys.T, spans), return_index=True, return_inverse=True)
    else:
        _, first, group = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    group = group.ravel()
    groups = {}
    members = np.argsort(group, kind="stable")
    bounds = np.searchsorted(group[members], np.arange(len(first) + 1))
    for k in np.argsort(first, kind="stable"):  # groups in order of first appearance
        i = int(first[k])  # a pair of the group: its key, with MJX's own value types
        key_types = (geom_type[g1[i]], geom_type[g2[i]])
        key_data = (dataid[g1[i]], dataid[g2[i]])
        key_dim = condim.dtype.type(dim[i])
        if hfield[i]:
            key = collision_driver.FunctionKey(key_types, key_data, key_dim, (int(xbound[i]), int(ybound[i])))
        else:
            key = collision_driver.FunctionKey(key_types, key_data, key_dim)
        rows = members[bounds[k] : bounds[k + 1]]
        groups[key] = list(zip(g1[rows].tolist(), g2[rows].tolist(), [-1] * len(rows)))
    return groups


def _concrete_hfield_bounds(m) -> bool:
    """Whether the heightfield grid bounds can be read as numbers (not traced)."""
    try:
        np.asarray(m._impl.geom_rbound_hfield if hasattr(m, "_impl") else m.geom_rbound)
    except Exception:  # a tracer: MJX's own loop handles it (as it always has)
        return False
    return True


_LOCK = threading.Lock()
_DEPTH = [0]


@contextlib.contextmanager
def numpy_collision_pairs(put_model: bool = False):
    """MJX enumerates and groups collision pairs with `geom_pairs` / `geom_groups` inside
    this block (make_data, tracing a step; ``put_model``: `validation_pairs`, for a
    `put_model` call alone).  Re-entrant (a block puts back what it found); the functions are
    equivalent, so another thread meanwhile sees the same pairs either way, and once no block
    is open MJX's own are back."""
    with _LOCK:
        _DEPTH[0] += 1
        found = collision_driver.geom_pairs, collision_driver._geom_groups
        collision_driver.geom_pairs, collision_driver._geom_groups = (validation_pairs if put_model else geom_pairs), geom_groups
    try:
        yield
    finally:
        with _LOCK:
            _DEPTH[0] -= 1
            collision_driver.geom_pairs, collision_driver._geom_groups = found if _DEPTH[0] else (_MJX_GEOM_PAIRS, _MJX_GEOM_GROUPS)


__all__ = ["geom_groups", "geom_pairs", "numpy_collision_pairs", "validation_pairs"]
