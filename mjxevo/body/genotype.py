"""Direct-encoded body genotype: a tree of core / brick / active-hinge modules.

Host-side only (plain Python + NumPy): genotypes are edited by the EA as trees and
turned into MJCF / template parameters before anything reaches JAX.

Conventions (SPEC 1):
- Every module has a local frame whose +x is its attachment axis (pointing away from
  its parent).  A child's frame is ``parent_frame @ FACE_ROTATION[face] @ Rx(90 * rotation)``.
- Every module occupies one cell of an integer 3-D grid; the core sits at (0, 0, 0) and a
  child attached at face ``f`` sits one cell further along that face's world direction.
  Two modules may never share a cell.
- Hinges carry ``controller``: an index into the body's parameter sets.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from mjxevo.body.grid import (BRICK, CHILD_FACES, CHILD_ROTATION, CORE, CORE_FACES, FACE_DIRECTIONS, FACE_ROTATION, FACE_STEP, HINGE,
                               IDENTITY_ROTATION, MODULE_TYPES, ROTATIONS, rx)
from mjxevo.body.layout import body_overlaps, cached_layout, fits_beside


@dataclass
class Module:
    type: str
    rotation: int = 0  # quarter turns about the attachment axis, 0..3
    controller: int = -1  # parameter-set index (hinges only)
    children: dict[str, "Module"] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.type not in MODULE_TYPES:
            raise ValueError(f"module type {self.type!r}: allowed {', '.join(MODULE_TYPES)}")
        if not 0 <= self.rotation <= 3:
            raise ValueError(f"module rotation {self.rotation}: allowed 0..3")
        for face in self.children:
            if face not in CHILD_FACES[self.type]:
                raise ValueError(f"{self.type} has no child face {face!r}: allowed {', '.join(CHILD_FACES[self.type])}")

    def to_dict(self) -> dict:
        d: dict = {"type": self.type}
        if self.type != CORE:
            d["rotation"] = self.rotation
        if self.type == HINGE:
            d["controller"] = self.controller
        if self.children:
            # Face order is fixed by CHILD_FACES so that JSON is canonical.
            d["children"] = {f: self.children[f].to_dict() for f in CHILD_FACES[self.type] if f in self.children}
        return d

    def copy(self) -> "Module":
        """A deep copy of the subtree (what copy.deepcopy gives, ~10x faster: the EA copies
        every parent it varies)."""
        new = object.__new__(Module)  # a valid module's copy is valid: no __post_init__ checks
        new.type, new.rotation, new.controller = self.type, self.rotation, self.controller
        new.children = {f: c.copy() for f, c in self.children.items()}
        return new

    @staticmethod
    def from_dict(d: dict) -> "Module":
        return Module(
            type=d["type"],
            rotation=int(d.get("rotation", 0)),
            controller=int(d.get("controller", -1)),
            children={f: Module.from_dict(c) for f, c in d.get("children", {}).items()},
        )


@dataclass(frozen=True)
class PlacedModule:
    """A module with its place in the body: grid cell and integer world rotation."""

    module: Module
    path: tuple[str, ...]  # faces from the core down to this module
    cell: tuple[int, int, int]
    rotation_matrix: np.ndarray  # local -> body frame, exact integers
    parent_index: int  # index into Body.placed(), -1 for the core
    depth: int


@dataclass
class Body:
    """A body genotype: the module tree plus the contents of its controller parameter sets.

    ``controller_genes`` [n_controllers, 5] is only read by the `evosearch` learner and
    written by Lamarckian inheritance; Bayesian optimisation learns from scratch.
    """

    core: Module
    n_controllers: int = 1
    controller_genes: np.ndarray | None = None
    # What other modules derive from the morphology (its layout, its template arrays), kept
    # with the body so that validating, preparing and re-writing it compute them once:
    # (what, parameters) -> (morphology_key() it was computed for, value).  An entry whose
    # key no longer matches (the tree was edited in place) is recomputed by its owner.
    derived: dict = field(default_factory=dict, repr=False, compare=False)

    # ---- traversal -----------------------------------------------------------------
    def placed(self) -> list[PlacedModule]:
        """Modules in depth-first order (core first, children in CHILD_FACES order)."""
        return [PlacedModule(m, path, cell, ROTATIONS[rot], parent, depth) for m, path, cell, rot, parent, depth in self._placement()]

    def _placement(self) -> list[tuple]:
        """`placed` with rotations as indices into `grid.ROTATIONS` (table look-ups, no
        matrix products): (module, path, cell, rotation, parent index, depth)."""
        out: list[tuple] = []
        stack = [(self.core, (), (0, 0, 0), IDENTITY_ROTATION, -1, 0)]
        while stack:
            m, path, cell, rot, parent, depth = stack.pop()
            me = len(out)
            out.append((m, path, cell, rot, parent, depth))
            for face in reversed(CHILD_FACES[m.type]):  # popped in CHILD_FACES order
                child = m.children.get(face)
                if child is not None:
                    step = FACE_STEP[rot, face]
                    stack.append((child, path + (face,), (cell[0] + step[0], cell[1] + step[1], cell[2] + step[2]),
                                  CHILD_ROTATION[rot, face, child.rotation % 4], me, depth + 1))
        return out

    def modules(self) -> Iterator[Module]:
        """Modules in the order of `placed()`, without computing cells and rotations
        (a plain tree walk: this sits in the hot path of every evaluation's bookkeeping)."""
        stack = [self.core]
        while stack:
            m = stack.pop()
            yield m
            stack.extend(m.children[f] for f in reversed(CHILD_FACES[m.type]) if f in m.children)

    @property
    def n_modules(self) -> int:
        return sum(1 for _ in self.modules())

    @property
    def n_hinges(self) -> int:
        return sum(m.type == HINGE for m in self.modules())

    def hinges(self) -> list[PlacedModule]:
        return [p for p in self.placed() if p.module.type == HINGE]

    def cells(self) -> list[tuple[int, int, int]]:
        return [p[2] for p in self._placement()]

    def is_valid(self, max_modules: int | None = None, geometry=None) -> bool:
        """No two modules on one cell, one core at the root, controller indices in range,
        at most ``max_modules``; with ``geometry`` also no interpenetration at rest."""
        cells = self.cells()
        if len(set(cells)) != len(cells):
            return False
        if geometry is not None:
            if body_overlaps(self, geometry):
                return False
        if self.core.type != CORE or any(m.type == CORE for m in list(self.modules())[1:]):
            return False
        for m in self.modules():
            if m.type == HINGE and not 0 <= m.controller < self.n_controllers:
                return False
        return max_modules is None or len(cells) <= max_modules

    def module_at(self, path: tuple[str, ...]) -> Module:
        m = self.core
        for face in path:
            m = m.children[face]
        return m

    def free_slots(self) -> list[tuple[tuple[str, ...], str]]:
        """(path of parent, face) pairs where a new module could go without overlap."""
        placement = self._placement()
        occupied = {p[2] for p in placement}
        slots = []
        for m, path, cell, rot, _, _ in placement:
            for face in CHILD_FACES[m.type]:
                if face in m.children:
                    continue
                step = FACE_STEP[rot, face]
                if (cell[0] + step[0], cell[1] + step[1], cell[2] + step[2]) not in occupied:
                    slots.append((path, face))
        return slots

    # ---- controller layout ------------------------------------------------------------
    def used_controller_sets(self) -> list[int]:
        """Distinct parameter-set indices the hinges use, sorted: the learner's k."""
        return sorted({m.controller for m in self.modules() if m.type == HINGE})

    def learn_dimension(self, genes_per_set: int = 5) -> int:
        return genes_per_set * max(1, len(self.used_controller_sets()))

    def hinge_set_slots(self) -> np.ndarray:
        """For each hinge (DFS order) the position of its set among used_controller_sets()."""
        controllers = [m.controller for m in self.modules() if m.type == HINGE]  # DFS order, as placed()
        position = {c: k for k, c in enumerate(sorted(set(controllers)))}
        return np.array([position[c] for c in controllers], dtype=np.int32)

    def neighbour_matrix(self, max_distance: int = 2) -> np.ndarray:
        """[h, h] bool: other hinges within grid Manhattan distance ``max_distance``."""
        cells = np.array([p.cell for p in self.hinges()], dtype=int).reshape(-1, 3)
        dist = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
        return (dist <= max_distance) & ~np.eye(len(cells), dtype=bool)

    # ---- serialisation ----------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {"n_controllers": self.n_controllers, "core": self.core.to_dict()}
        if self.controller_genes is not None:
            d["controller_genes"] = np.asarray(self.controller_genes, dtype=float).round(12).tolist()
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @staticmethod
    def from_dict(d: dict) -> "Body":
        genes = d.get("controller_genes")
        body = Body(
            core=Module.from_dict(d["core"]),
            n_controllers=int(d.get("n_controllers", 1)),
            controller_genes=None if genes is None else np.asarray(genes, dtype=float),
        )
        if body.core.type != CORE:
            raise ValueError("a body's root must be a core module")
        return body

    @staticmethod
    def from_json(text: str) -> "Body":
        return Body.from_dict(json.loads(text))

    def copy(self) -> "Body":
        """A deep copy of the genotype.  The derived values come along (shared: nobody edits
        them): each is checked against the morphology on use, so after an edit of the copy
        they are recomputed, and a copy left as it was (a mutation that switches controllers,
        or none) keeps its parent's layout."""
        return Body(self.core.copy(), self.n_controllers,
                    None if self.controller_genes is None else self.controller_genes.copy(), dict(self.derived))

    def morphology_key(self) -> tuple:
        """Hashable key of the morphology alone (types, rotations, faces; no controllers),
        cheap enough to check a cached derived value against on every use: the modules in
        depth-first order, each as (face, type, rotation, number of children)."""
        out = []
        stack = [("", self.core)]
        while stack:
            face, m = stack.pop()
            out.append((face, m.type, m.rotation, len(m.children)))
            stack.extend((f, m.children[f]) for f in reversed(CHILD_FACES[m.type]) if f in m.children)
        return tuple(out)

    def derive(self, what, compute, key: tuple | None = None):
        """``compute(self)``, kept in `derived` under ``what`` for this morphology (``key``:
        `morphology_key()`, when the caller has it already)."""
        key = self.morphology_key() if key is None else key
        hit = self.derived.get(what)
        if hit is not None and hit[0] == key:
            return hit[1]
        return self.keep(what, key, compute(self))

    def kept(self, what, key: tuple):
        """The value kept under ``what`` for the morphology ``key``, or None (for callers that
        compute the missing values of many bodies at once)."""
        hit = self.derived.get(what)
        return hit[1] if hit is not None and hit[0] == key else None

    def keep(self, what, key: tuple, value):
        """Keep ``value`` under ``what`` for the morphology ``key``; returns it."""
        self.derived[what] = (key, value)
        return value

    def structure_key(self) -> str:
        """Canonical string of the morphology alone (no controller indices or genes)."""

        def strip(m: Module) -> dict:
            return {"t": m.type, "r": m.rotation, "c": {f: strip(c) for f, c in sorted(m.children.items())}}

        return json.dumps(strip(self.core), sort_keys=True, separators=(",", ":"))


# ---- random generation -----------------------------------------------------------------


def random_module(rng: np.random.Generator, n_controllers: int, brick_probability: float = 0.5) -> Module:
    kind = BRICK if rng.random() < brick_probability else HINGE
    return Module(
        type=kind,
        rotation=int(rng.integers(4)),
        controller=int(rng.integers(n_controllers)) if kind == HINGE else -1,
    )


# Rejection draws of an add before the possible adds are enumerated (see add_random_module).
ADD_REJECTION_DRAWS = 32


def add_random_module(body: Body, rng: np.random.Generator, brick_probability: float = 0.5, geometry=None) -> bool:
    """Attach one random module at a uniformly chosen free slot (in place). False if none fits.

    With ``geometry`` (a ModuleGeometry) an add whose module would interpenetrate a separate
    rigid part of the body at rest is not possible either, like one landing on an occupied
    cell (SPEC 1: modules may not overlap; a hinge is longer than a grid cell, so a free
    cell is not enough).  The draw (slot, module) is then repeated: the result is uniform
    over the possible adds.  After ``ADD_REJECTION_DRAWS`` impossible draws the possible
    (slot, type, rotation) adds are enumerated and one is drawn uniformly, so this always
    terminates and says False only when no add fits.  Without ``geometry`` only cells count.
    """
    slots = body.free_slots()
    if not slots:
        return False
    for _ in range(ADD_REJECTION_DRAWS if geometry is not None else 1):
        path, face = slots[int(rng.integers(len(slots)))]
        module = random_module(rng, body.n_controllers, brick_probability)
        if geometry is None or _fits_at_rest(body, path, face, module, geometry):
            body.module_at(path).children[face] = module
            return True
    possible = [
        (path, face, kind, rotation)
        for path, face in slots
        for kind in (BRICK, HINGE)
        for rotation in range(4)
        if _fits_at_rest(body, path, face, Module(kind, rotation, 0 if kind == HINGE else -1), geometry)
    ]
    if not possible:
        return False
    weights = np.array([brick_probability if p[2] == BRICK else 1 - brick_probability for p in possible])
    path, face, kind, rotation = possible[int(rng.choice(len(possible), p=weights / weights.sum()))]
    controller = int(rng.integers(body.n_controllers)) if kind == HINGE else -1
    body.module_at(path).children[face] = Module(kind, rotation, controller)
    return True


def add_random_modules(body: Body, rng: np.random.Generator, count: int, brick_probability: float = 0.5,
                       max_modules: int | None = None) -> None:
    """``count`` times `add_random_module` (cells only, no geometry) while the body has fewer
    than ``max_modules`` modules, in place: the same draws and the same body, from one walk
    of the body instead of one per add (a template growth looks ahead of ~1,000 bodies by two
    adds each: mjxevo.sim.templates.template_host).  The free slots after the first add follow from
    those before it: the new module's cell is taken, its own faces open where its place in
    `Body.placed`'s order puts them."""
    placement = body._placement()
    n = len(placement)
    occupied = {p[2] for p in placement}
    slots = []  # (order key, path, face, target cell), in free_slots() order
    for i, (m, path, cell, rot, _, _) in enumerate(placement):
        for face in CHILD_FACES[m.type]:
            if face not in m.children:
                step = FACE_STEP[rot, face]
                target = (cell[0] + step[0], cell[1] + step[1], cell[2] + step[2])
                if target not in occupied:
                    slots.append(((i, 0), path, face, target))
    for k in range(count):
        if max_modules is not None and n >= max_modules:
            return
        if not slots:
            return  # no add fits, now or after (the body does not change)
        if k >= 2:  # past the one step this function follows: from scratch
            add_random_module(body, rng, brick_probability)
            n += 1
            continue
        (parent, _), path, face, target = slots[int(rng.integers(len(slots)))]
        module = random_module(rng, body.n_controllers, brick_probability)
        body.module_at(path).children[face] = module
        n += 1
        if k >= 1:  # the following adds (if any) from scratch
            continue
        # The slots after this add: the taken cell's go, the new module's faces come in at its
        # place in depth-first order (after the subtrees of its parent's earlier faces).
        _, _, cell, rot, _, _ = placement[parent]
        size = [1] * len(placement)
        for i in range(len(placement) - 1, 0, -1):
            size[placement[i][4]] += size[i]
        order = CHILD_FACES[placement[parent][0].type]
        before = [j for j in range(parent + 1, len(placement)) if placement[j][4] == parent and order.index(placement[j][1][-1]) < order.index(face)]
        place = max([parent + 1] + [j + size[j] for j in before])
        occupied.add(target)
        own_rot = CHILD_ROTATION[rot, face, module.rotation % 4]
        own = []
        for child_face in CHILD_FACES[module.type]:
            step = FACE_STEP[own_rot, child_face]
            cell2 = (target[0] + step[0], target[1] + step[1], target[2] + step[2])
            if cell2 not in occupied:
                own.append(((place, -1), path + (face,), child_face, cell2))
        kept = [s for s in slots if s[3] != target]
        at = next((j for j, s in enumerate(kept) if s[0] >= (place, -1)), len(kept))
        slots = kept[:at] + own + kept[at:]


def _fits_at_rest(body: Body, path: tuple[str, ...], face: str, module: Module, geometry) -> bool:
    """Whether ``module`` at (path, face) leaves the body free of interpenetration at rest:
    the body itself free of it (kept with the body) and the new module's boxes clear of the
    body's (`fits_beside`, from the body's kept layout: no layout per add tried)."""
    key = body.morphology_key()
    if body_overlaps(body, geometry, key):
        return False
    return fits_beside(cached_layout(body, geometry, key), geometry, path, face, module)


def random_genes(rng: np.random.Generator, n_controllers: int, genes_per_set: int = 5) -> np.ndarray:
    return rng.random((n_controllers, genes_per_set))


def random_body(
    rng: np.random.Generator,
    n_modules: int,
    n_controllers: int = 1,
    brick_probability: float = 0.5,
    genes_per_set: int = 5,
    geometry=None,
) -> Body:
    """A body of ``n_modules`` modules (core included), grown one free slot at a time
    (with ``geometry``: one possible add at a time, see add_random_module)."""
    if n_modules < 1:
        raise ValueError(f"n_modules {n_modules}: must be >= 1")
    body = Body(Module(CORE), n_controllers, random_genes(rng, n_controllers, genes_per_set))
    while body.n_modules < n_modules:
        if not add_random_module(body, rng, brick_probability, geometry):
            break
    return body


__all__ = [
    "BRICK",
    "CHILD_FACES",
    "CORE",
    "CORE_FACES",
    "FACE_DIRECTIONS",
    "FACE_ROTATION",
    "HINGE",
    "Body",
    "Module",
    "PlacedModule",
    "add_random_module",
    "random_body",
    "random_genes",
    "random_module",
    "rx",
]

