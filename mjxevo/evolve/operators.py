"""Evolutionary operators on body genotypes (SPEC 5). Host-side, pure NumPy.

Design
------
- Every random choice comes from an explicit ``np.random.Generator`` argument; nothing
  reads a global RNG, so a run is a function of its seed.  The *number* of draws an
  operator makes is fixed wherever that is cheap (crossover always draws a face, two
  rotations and one swap mask), so that changing one operator's outcome does not shift
  the random stream of unrelated decisions more than necessary.
- No operator edits its inputs: bodies are deep-copied before they are changed.
- Body size counts the core (as ``Body.n_modules`` and ``random_body`` do): an initial
  size of 5 means the core plus 4 modules, and ``max_modules`` bounds the same count.
- Overlaps are never allowed (SPEC 1): neither two modules on one grid cell nor boxes of
  separate rigid parts interpenetrating at rest (a hinge is 0.0837 m from slot to slot,
  longer than a 0.0603 m cell, so a free cell is not enough; with self-collision such a
  body would start in deep contact, see docs/design.md).  Adds only use possible adds
  (``genotype.add_random_module`` with the geometry).  Crossover can create overlaps,
  because the transplanted subtree meets the other parent's remaining subtrees and its
  root gets a new rotation; those are resolved by *pruning*: repeatedly, the first module
  of the transplanted subtree (depth-first order) whose cell is taken by a module of the
  receiving body, or whose boxes interpenetrate one of the rest, is removed together with
  its own subtree.  Pruning (rather than re-drawing the rotation) keeps the rotation
  uniformly random and the result deterministic.
- The size bound (``BodyConfig.max_modules``) can be exceeded by crossover: the
  transplanted subtree is then trimmed, one depth-first-last module (always a leaf) at a
  time, until the child fits; the offspring's ``bound_hit`` flag records it.  The rest of
  the receiving body is never touched, so it alone always fits (it is a subset of a
  valid parent).  A mutation "add" on a body at the bound adds nothing and reports
  ``bound_hit``.
- Tournaments draw participants with replacement; the best wins, ties go to the first
  drawn participant; NaN fitness ranks below every number.

Deviations / choices worth knowing
----------------------------------
- The paper says a mutation adds/removes "a random number of modules"; SPEC 5 (the
  authors' code) adds one module or removes one module with its subtree.  We follow SPEC.
- Parent pairs: a pair's second member is re-drawn while it equals the first, and a pair
  already chosen is re-drawn, both by rejection (as Revolve2's ``multiple_unique``).
  Rejection is bounded: after ``max_attempts`` failures the pair is completed by
  tournaments restricted to the still-possible candidates, which cannot loop.  With
  fewer than two individuals there is no pair (ValueError); if more pairs are asked for
  than exist (n (n-1) / 2), pairs repeat once every distinct pair has been used.
- Survivors: each of the ``n`` survivors is the winner of a tournament of ``k`` among the
  not-yet-chosen individuals (so indices are unique by construction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import (
    CORE_FACES,
    HINGE,
    Body,
    Module,
    add_random_module,
    random_body,
)
from mjxevo.body.layout import body_overlaps
from mjxevo.config import BodyConfig, EvolveConfig

MUTATIONS = ("add", "remove", "switch", "none")


# ---- initial population ---------------------------------------------------------------


def initial_population(
    rng: np.random.Generator,
    population_size: int,
    body_cfg: BodyConfig,
    n_controllers: int,
    genes_per_set: int = 5,
) -> list[Body]:
    """``population_size`` random bodies, sizes uniform in [min, max] (inclusive, core counted).

    Each module goes on a uniformly chosen free slot, is a brick with probability
    ``brick_probability`` (else a hinge with a uniform controller index), with a uniform
    rotation: all of that is ``genotype.random_body``.
    """
    lo, hi = body_cfg.initial_modules_min, body_cfg.initial_modules_max
    if not 1 <= lo <= hi:
        raise ValueError(f"initial module range [{lo}, {hi}] is empty or below 1")
    if hi > body_cfg.max_modules:
        raise ValueError(f"initial_modules_max {hi} exceeds max_modules {body_cfg.max_modules}")
    bodies = []
    for _ in range(population_size):
        size = int(rng.integers(lo, hi + 1))
        bodies.append(random_body(rng, size, n_controllers, body_cfg.brick_probability, genes_per_set, body_cfg.geometry))
    return bodies


# ---- selection ------------------------------------------------------------------------


def _ranking_key(fitness: np.ndarray) -> np.ndarray:
    # NaN would make argmax pick it (NumPy treats NaN as the maximum); rank it lowest.
    f = np.asarray(fitness, dtype=float)
    return np.where(np.isnan(f), -np.inf, f)


def tournament(
    rng: np.random.Generator,
    fitness: np.ndarray,
    k: int,
    candidates: np.ndarray | list[int] | None = None,
) -> int:
    """Index (into ``fitness``) of the winner of a tournament of ``k``.

    Participants are drawn uniformly with replacement from ``candidates`` (default: all);
    the best wins, ties go to the participant drawn first (``argmax`` returns the first).
    """
    key = _ranking_key(fitness)
    return _tournament(rng, key, np.arange(len(key)) if candidates is None else np.asarray(candidates, dtype=int), k)


def _tournament(rng: np.random.Generator, key: np.ndarray, pool: np.ndarray, k: int) -> int:
    """`tournament` over ``pool`` (indices) with the ranking ``key`` computed once by the caller."""
    if len(pool) == 0:
        raise ValueError("tournament over an empty candidate set")
    if k < 1:
        raise ValueError(f"tournament size {k}: must be >= 1")
    participants = pool[rng.integers(len(pool), size=k)]
    return int(participants[int(np.argmax(key[participants]))])


def select_parent_pairs(
    rng: np.random.Generator,
    fitness: np.ndarray,
    n_pairs: int = 5,
    k: int = 4,
    max_attempts: int = 100,
) -> list[tuple[int, int]]:
    """``n_pairs`` pairs of distinct indices, no unordered pair twice; members by tournaments of ``k``.

    See the module docstring for the bounded rejection and its fallback.
    """
    n = len(fitness)
    if n < 2:
        raise ValueError(f"parent pairs need at least 2 individuals, got {n}")
    max_pairs = n * (n - 1) // 2
    key, everyone = _ranking_key(fitness), np.arange(n)
    pairs: list[tuple[int, int]] = []
    used: set[frozenset[int]] = set()
    for _ in range(n_pairs):
        if len(used) == max_pairs:
            used.clear()  # every distinct pair is taken: allow repeats (documented)
        pair = None
        for _ in range(max_attempts):
            p1 = _tournament(rng, key, everyone, k)
            p2 = _tournament(rng, key, everyone, k)
            tries = 0
            while p2 == p1 and tries < max_attempts:
                p2 = _tournament(rng, key, everyone, k)
                tries += 1
            if p2 != p1 and frozenset((p1, p2)) not in used:
                pair = (p1, p2)
                break
        if pair is None:
            # Fallback that always terminates: the first member among individuals that
            # still have an unused partner, the second among those partners.
            partners = {i: [j for j in range(n) if j != i and frozenset((i, j)) not in used] for i in range(n)}
            p1 = tournament(rng, fitness, k, [i for i in range(n) if partners[i]])
            p2 = tournament(rng, fitness, k, partners[p1])
            pair = (p1, p2)
        used.add(frozenset(pair))
        pairs.append(pair)
    return pairs


def select_survivors(rng: np.random.Generator, fitness: np.ndarray, n_survivors: int, k: int = 4) -> np.ndarray:
    """``n_survivors`` unique indices, each the winner of a tournament of ``k`` among the unchosen."""
    n = len(fitness)
    if not 0 <= n_survivors <= n:
        raise ValueError(f"cannot select {n_survivors} survivors out of {n}")
    key = _ranking_key(fitness)
    remaining = np.arange(n)
    chosen = []
    for _ in range(n_survivors):
        winner = _tournament(rng, key, remaining, k)
        chosen.append(winner)
        remaining = remaining[remaining != winner]
    return np.array(chosen, dtype=int)


# ---- crossover ------------------------------------------------------------------------


def _subtree_paths(body: Body, face: str) -> list[tuple[str, ...]]:
    """Paths (DFS order) of the modules in the subtree at core face ``face``."""
    return [p.path for p in body.placed() if p.path[:1] == (face,)]


def _remove(body: Body, path: tuple[str, ...]) -> None:
    del body.module_at(path[:-1]).children[path[-1]]


def _prune_overlaps(body: Body, face: str, geometry=None) -> int:
    """Remove transplanted modules (subtree at ``face``) that overlap the rest (a cell, or
    with ``geometry`` interpenetrating boxes at rest). Returns modules removed.

    Repeatedly, the first clashing transplanted module (depth-first order) goes with its
    subtree.  A removal moves no other box and changes no other pair's collision filter, so
    the body's overlaps after it are those before it less the removed modules' pairs: the
    body is laid out and checked once, then pruned on that list."""
    placed = body._placement()  # (module, path, cell, rotation, parent, depth)
    others = {p[2] for p in placed if p[1][:1] != (face,)}
    moved = [i for i, p in enumerate(placed) if p[1][:1] == (face,)]
    if not moved:
        return 0
    transplanted = set(moved)
    on_cell = {i for i in moved if placed[i][2] in others}
    # The donor was valid and its subtree moved rigidly, so every interpenetration pairs a
    # transplanted module with one of the rest.
    pairs = [(a, b) for a, b, _ in body_overlaps(body, geometry)] if geometry is not None else []
    gone: set[int] = set()
    removed = 0
    while True:
        clashing = on_cell - gone
        for a, b in pairs:
            if a not in gone and b not in gone:
                clashing.update(i for i in (a, b) if i in transplanted)
        if not clashing:
            return removed
        path = placed[min(clashing)][1]
        subtree = [i for i in moved if i not in gone and placed[i][1][: len(path)] == path]
        removed += len(subtree)
        gone.update(subtree)
        _remove(body, path)


def _trim_to_bound(body: Body, face: str, max_modules: int | None) -> bool:
    """Drop depth-first-last modules of the subtree at ``face`` until the body fits. True if
    trimmed.  The last module of a depth-first (pre-order) listing is a leaf, and the listing
    after its removal is the same less it: the modules go from the end of one listing."""
    if max_modules is None:
        return False
    excess = body.n_modules - max_modules
    if excess <= 0:
        return False
    paths = _subtree_paths(body, face)
    if excess > len(paths):  # cannot happen for valid parents: the rest is a subset of one
        raise ValueError(f"body of {body.n_modules} modules cannot fit max_modules {max_modules}")
    for path in reversed(paths[-excess:]):
        _remove(body, path)
    return True


def _transplant(receiver: Body, face: str, subtree: Module | None, rotation: int) -> Body:
    child = receiver.copy()
    child.core.children.pop(face, None)
    if subtree is not None:
        graft = Module.from_dict(subtree.to_dict())  # deep copy, detached from the donor
        graft.rotation = rotation
        child.core.children[face] = graft
    return child


def crossover_with_bounds(
    rng: np.random.Generator,
    a: Body,
    b: Body,
    max_modules: int | None = None,
    geometry=None,
) -> tuple[tuple[Body, Body], tuple[bool, bool]]:
    """Crossover (see ``crossover``) that also enforces ``max_modules``; returns children and bound hits.
    With ``geometry`` transplanted modules that would interpenetrate the rest are pruned too."""
    if a.n_controllers != b.n_controllers:
        raise ValueError(f"parents have {a.n_controllers} and {b.n_controllers} parameter sets")
    face = CORE_FACES[int(rng.integers(len(CORE_FACES)))]
    rot_a, rot_b = (int(r) for r in rng.integers(4, size=2))  # always drawn: fixed stream use
    swap = rng.random(a.n_controllers) < 0.5

    child_a = _transplant(a, face, b.core.children.get(face), rot_a)
    child_b = _transplant(b, face, a.core.children.get(face), rot_b)
    _prune_overlaps(child_a, face, geometry)
    _prune_overlaps(child_b, face, geometry)
    hits = (_trim_to_bound(child_a, face, max_modules), _trim_to_bound(child_b, face, max_modules))

    if a.controller_genes is not None and b.controller_genes is not None:
        ga, gb = np.array(a.controller_genes, dtype=float), np.array(b.controller_genes, dtype=float)
        child_a.controller_genes = np.where(swap[:, None], gb, ga)
        child_b.controller_genes = np.where(swap[:, None], ga, gb)
    return (child_a, child_b), hits


def crossover(rng: np.random.Generator, a: Body, b: Body, max_modules: int | None = None, geometry=None) -> tuple[Body, Body]:
    """Two children: swap the subtrees at one uniformly chosen core face between ``a`` and ``b``.

    A face may be empty in one parent or both (then the child has no subtree there / the
    children equal the parents in morphology).  The transplanted subtree's root gets a new
    uniform rotation; overlaps it causes are pruned (module docstring).  Each row of
    ``controller_genes`` is swapped between the children with probability 0.5.
    """
    children, _ = crossover_with_bounds(rng, a, b, max_modules, geometry)
    return children


# ---- mutation -------------------------------------------------------------------------


def mutate_controller_genes(rng: np.random.Generator, genes: np.ndarray, sigma: float = 0.1) -> np.ndarray:
    """Evosearch (SPEC 8): add N(0, sigma) to every gene, clip to [0, 1]. Returns a new array."""
    g = np.asarray(genes, dtype=float)
    return np.clip(g + rng.normal(0.0, sigma, size=g.shape), 0.0, 1.0)


def mutate(
    rng: np.random.Generator,
    body: Body,
    body_cfg: BodyConfig,
    evolve_cfg: EvolveConfig,
    mutate_genes: bool = False,
    gene_sigma: float = 0.1,
) -> tuple[Body, str, bool]:
    """One of add / remove / switch / none (SPEC 5) on a copy of ``body``.

    Returns (new body, mutation name, bound_hit).  ``bound_hit`` is True only when an add
    was drawn and the body is already at ``max_modules``.  With ``mutate_genes`` (the
    evosearch learner) the controller genes are also perturbed, after the structural draw.
    """
    child = body.copy()
    r = rng.random()
    bound_hit = False
    p_add = evolve_cfg.p_add
    p_remove = p_add + evolve_cfg.p_remove
    p_switch = p_remove + evolve_cfg.p_switch
    if r < p_add:
        name = "add"
        if child.n_modules >= body_cfg.max_modules:
            bound_hit = True
        else:
            add_random_module(child, rng, body_cfg.brick_probability, body_cfg.geometry)  # False if none fits
    elif r < p_remove:
        name = "remove"
        paths = [p.path for p in child.placed()[1:]]  # never the core
        if paths:
            _remove(child, paths[int(rng.integers(len(paths)))])
    elif r < p_switch:
        name = "switch"
        for p in child.placed():
            if p.module.type == HINGE and rng.random() < evolve_cfg.switch_redraw_probability:
                p.module.controller = int(rng.integers(child.n_controllers))
    else:
        name = "none"
    if mutate_genes and child.controller_genes is not None:
        child.controller_genes = mutate_controller_genes(rng, child.controller_genes, gene_sigma)
    return child, name, bound_hit


# ---- offspring ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Offspring:
    body: Body
    parents: tuple[int, int]  # indices into the population list
    mutation: str  # one of MUTATIONS
    bound_hit: bool  # the max_modules bound was hit in crossover or mutation


def make_offspring(
    rng: np.random.Generator,
    bodies: list[Body],
    fitness: np.ndarray,
    body_cfg: BodyConfig,
    evolve_cfg: EvolveConfig,
    mutate_genes: bool = False,
    gene_sigma: float = 0.1,
) -> list[Offspring]:
    """``evolve_cfg.offspring`` children: pairs by tournament, crossover, then one mutation each.

    An odd offspring count makes one pair more and drops its second child.
    """
    if len(bodies) != len(fitness):
        raise ValueError(f"{len(bodies)} bodies but {len(fitness)} fitness values")
    n_pairs = (evolve_cfg.offspring + 1) // 2
    pairs = select_parent_pairs(rng, fitness, n_pairs, evolve_cfg.parent_tournament)
    out: list[Offspring] = []
    for i, j in pairs:
        children, cross_hits = crossover_with_bounds(rng, bodies[i], bodies[j], body_cfg.max_modules, body_cfg.geometry)
        for child, cross_hit in zip(children, cross_hits):
            if len(out) == evolve_cfg.offspring:
                break
            mutated, name, mut_hit = mutate(rng, child, body_cfg, evolve_cfg, mutate_genes, gene_sigma)
            assert mutated.is_valid(body_cfg.max_modules, body_cfg.geometry)
            out.append(Offspring(mutated, (i, j), name, bool(cross_hit or mut_hit)))
    return out


__all__ = [
    "MUTATIONS",
    "Offspring",
    "crossover",
    "crossover_with_bounds",
    "initial_population",
    "make_offspring",
    "mutate",
    "mutate_controller_genes",
    "select_parent_pairs",
    "select_survivors",
    "tournament",
]
