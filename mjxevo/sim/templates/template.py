"""Templates: one kinematic tree that hosts many different bodies, so MJX compiles once.

MJX treats the tree (`body_parentid`, joints, `geom_bodyid`, ...) as static, while
positions, orientations, sizes and masses are ordinary batched arrays.  A body's
static structure is only the *unordered* tree of its rigid clusters (core + bricks,
or a hinge's moving link + bricks) with a number of geoms per cluster: attachment
faces, rotations and child order all live in `body_pos` / `body_quat` / `geom_*`.

A `Template` is such a tree with a geom budget per node.  A body fits when its cluster
tree embeds into the template (root onto root, children injectively onto children,
geom counts within budget); unused template nodes and geom slots are *parked*: tiny,
massless-ish, with contacts switched off and zero actuator gains.  Templates grow
with the population: when a body does not fit, the template becomes the union of the
old one and the bodies that did not fit, plus headroom (see docs/design.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from mjxevo.body.genotype import BRICK, CHILD_FACES, HINGE
from mjxevo.body.layout import BodyLayout
from mjxevo.body.mjcf import NodeSpec, nodes_from_layout, parked_geom


@dataclass(frozen=True)
class Template:
    parents: tuple[int, ...]  # preorder: parents[i] < i, parents[0] = -1
    geom_slots: tuple[int, ...]

    @property
    def n_nodes(self) -> int:
        return len(self.parents)

    @property
    def n_hinges(self) -> int:
        return self.n_nodes - 1

    @property
    def n_geoms(self) -> int:
        return sum(self.geom_slots)

    def children(self, i: int) -> list[int]:
        return [j for j, p in enumerate(self.parents) if p == i]


# ---- a mutable tree used while building and matching templates ----------------------------


@dataclass(eq=False)
class _Node:
    geoms: int
    children: list["_Node"]
    index: int = -1  # template node or body cluster index it stands for
    shape: int = -1  # a body node's interned shape (`_Shapes`); template nodes have none
    _size: int = 0  # the subtree's node count, once computed (0: not yet; `_merge` resets it)

    def size(self) -> int:
        if not self._size:
            self._size = 1 + sum(c.size() for c in self.children)
        return self._size


def _from_parents(parents, geoms) -> _Node:
    nodes = [_Node(g, [], i) for i, g in enumerate(geoms)]
    for i, p in enumerate(parents):
        if p >= 0:
            nodes[p].children.append(nodes[i])
    return nodes[0]


def _from_template(t: Template) -> _Node:
    return _from_parents(t.parents, t.geom_slots)


class ClusterTree(NamedTuple):
    """What a template must host of a body: its cluster tree and each cluster's geom count."""

    parents: tuple[int, ...]
    geoms: tuple[int, ...]


def cluster_tree(lay: BodyLayout) -> ClusterTree:
    return ClusterTree(tuple(c.parent for c in lay.clusters), tuple(len(c.geoms) for c in lay.clusters))


def body_cluster_tree(body) -> ClusterTree:
    """`cluster_tree` of a body's layout from its module tree alone (no geometry): the core
    and the bricks and hinge frames of a cluster are its geoms, a hinge's moving link (two
    servo boxes) starts a new cluster, clusters numbered as `layout` numbers them (hinges in
    depth-first order).  For growing templates over many bodies at once."""
    parents, geoms = [-1], [1]
    stack = [(body.core, 0)]  # (module, cluster its geoms go into), depth first as Body.placed()
    while stack:
        m, cluster = stack.pop()
        own = cluster
        if m.type == BRICK:
            geoms[cluster] += 1
        elif m.type == HINGE:
            geoms[cluster] += 1  # the frame, fixed to the parent's cluster
            own = len(parents)
            parents.append(cluster)
            geoms.append(2)  # servo1 + servo2
        stack.extend((m.children[f], own) for f in reversed(CHILD_FACES[m.type]) if f in m.children)
    return ClusterTree(tuple(parents), tuple(geoms))


def _tree(lay: BodyLayout | ClusterTree) -> ClusterTree:
    return lay if isinstance(lay, ClusterTree) else cluster_tree(lay)


def _from_layout(lay: BodyLayout | ClusterTree) -> _Node:
    tree = _tree(lay)
    return _from_parents(tree.parents, tree.geoms)


def _to_template(root: _Node) -> Template:
    parents, slots = [], []

    def visit(n: _Node, parent: int):
        me = len(parents)
        parents.append(parent)
        slots.append(n.geoms)
        # Larger subtrees first: a canonical order, so equal trees give equal templates.
        for c in sorted(n.children, key=lambda c: (-c.size(), -c.geoms)):
            visit(c, me)

    visit(root, -1)
    return Template(tuple(parents), tuple(slots))


class _Matcher:
    """Does template subtree t host body subtree b?  Memoised bipartite matching, over body
    subtree *shapes* (`_Shapes`): bodies share most of their subtrees (a hinge with nothing
    on it, ...), so a union over thousands of bodies matches each shape against a node once.
    The memo holds while the template tree stands still: `forget` it when the tree grows."""

    def __init__(self) -> None:
        self.memo: dict[tuple[int, int], bool] = {}

    def forget(self) -> None:
        self.memo.clear()

    def match(self, t: _Node, b: _Node) -> bool:
        key = (id(t), b.shape)
        hit = self.memo.get(key)
        if hit is None:
            hit = self.memo[key] = self._match(t, b)
        return hit

    def _match(self, t: _Node, b: _Node) -> bool:
        if b.geoms > t.geoms or len(b.children) > len(t.children) or b.size() > t.size():
            return False
        return _assignment([[self.match(tc, bc) for tc in t.children] for bc in b.children]) is not None


def _assignment(ok: list[list[bool]]) -> dict[int, int] | None:
    """A perfect matching of rows (body children) into columns (template children) where
    ``ok[row][column]``: {column: row}, by augmenting paths (rows in order, columns in
    order, so the same ``ok`` gives the same matching), or None when there is none."""
    owner: dict[int, int] = {}

    def augment(k: int, seen: set) -> bool:
        for j, can in enumerate(ok[k]):
            if can and j not in seen:
                seen.add(j)
                if j not in owner or augment(owner[j], seen):
                    owner[j] = k
                    return True
        return False

    return owner if all(augment(k, set()) for k in range(len(ok))) else None


class _Shapes:
    """Interned shapes of body subtrees: (geom count, children's shapes in order) -> an id,
    with each shape's geom count, children and size (what the embedder matches on)."""

    def __init__(self) -> None:
        self.ids: dict[tuple, int] = {}
        self.geoms: list[int] = []
        self.children: list[tuple[int, ...]] = []
        self.size: list[int] = []

    def intern(self, geoms: int, children: tuple[int, ...]) -> int:
        key = (geoms, children)
        sid = self.ids.get(key)
        if sid is None:
            sid = self.ids[key] = len(self.geoms)
            self.geoms.append(geoms)
            self.children.append(children)
            self.size.append(1 + sum(self.size[c] for c in children))
        return sid

    def mark(self, root: _Node) -> _Node:
        """Give every node of a body tree its shape id (children before parents)."""
        order, stack = [], [root]
        while stack:
            n = stack.pop()
            order.append(n)
            stack.extend(n.children)
        for n in reversed(order):
            n.shape = self.intern(n.geoms, tuple(c.shape for c in n.children))
        return root


def _merge(into: _Node, other: _Node, matcher: _Matcher) -> None:
    """Grow ``into`` in place until it hosts ``other`` (greedy union of unordered trees).

    ``matcher``'s memo is forgotten whenever a node grows, so that no answer about a grown
    subtree is read again."""
    if other.geoms > into.geoms:
        into.geoms = other.geoms
        matcher.forget()
    free = list(into.children)
    for child in sorted(other.children, key=lambda c: -c.size()):
        hosts = [t for t in free if matcher.match(t, child)]
        if hosts:
            free.remove(min(hosts, key=lambda t: t.size()))
        elif free:
            # Grow the most similar free subtree rather than adding a new branch.
            best = max(free, key=lambda t: (min(t.size(), child.size()), -abs(t.geoms - child.geoms)))
            free.remove(best)
            _merge(best, child, matcher)
        else:
            into.children.append(_copy(child))
            matcher.forget()
    into._size = 0  # it may have grown: its size is counted again when asked


def _copy(n: _Node) -> _Node:
    return _Node(n.geoms, [_copy(c) for c in n.children])


def union(template: Template | None, layouts: list[BodyLayout | ClusterTree], geom_headroom: int = 0) -> Template:
    """The smallest-we-can-greedily-find template hosting ``template`` and every layout.

    Trees are merged largest first; a tree that the union so far already hosts is not
    merged at all (a greedy merge of it could only add nodes), so a growth over thousands
    of bodies costs a memoised match for most of them."""
    root = _from_template(template) if template is not None else _Node(0, [])
    matcher, shapes = _Matcher(), _Shapes()
    for tree in sorted(dict.fromkeys(map(_tree, layouts)), key=lambda t: -len(t.parents)):  # repeats once, in order
        body = shapes.mark(_from_layout(tree))
        if not matcher.match(root, body):
            _merge(root, body, matcher)
    if geom_headroom:
        stack = [root]
        while stack:
            n = stack.pop()
            n.geoms += geom_headroom
            stack.extend(n.children)
    return _to_template(root)


class _Embedder:
    """`embed` into one template, with every answer kept: which template node hosts which
    body subtree, memoised over subtree *shapes* (a subtree's geom count and its children's
    shapes in order, interned), so the many bodies written into one template share their
    matching (a template growth re-embeds every live body).  The matching is `_Matcher`'s,
    step for step, so a body gets the same nodes as from it."""

    def __init__(self, template: Template):
        self.geoms = template.geom_slots
        self.children: list[list[int]] = [[] for _ in template.parents]
        for i, p in enumerate(template.parents):
            if p >= 0:
                self.children[p].append(i)
        self.size = [1] * template.n_nodes
        for i in range(template.n_nodes - 1, 0, -1):  # preorder: children after their parent
            self.size[template.parents[i]] += self.size[i]
        self.shapes = _Shapes()
        self.memo: dict[tuple[int, int], tuple[int, ...] | None] = {}  # (node, shape) -> node of each child

    def match(self, t: int, s: int) -> tuple[int, ...] | None:
        """The template child hosting each child of shape ``s`` under node ``t``, or None."""
        key = (t, s)
        if key in self.memo:
            return self.memo[key]
        shapes = self.shapes
        kids, t_kids = shapes.children[s], self.children[t]
        out = None
        if shapes.geoms[s] <= self.geoms[t] and len(kids) <= len(t_kids) and shapes.size[s] <= self.size[t]:
            owner = _assignment([[self.match(tc, bc) is not None for tc in t_kids] for bc in kids])
            if owner is not None:
                hosts = [0] * len(kids)
                for j, k in owner.items():
                    hosts[k] = t_kids[j]
                out = tuple(hosts)
        self.memo[key] = out
        return out

    def __call__(self, tree: ClusterTree) -> list[int] | None:
        n = len(tree.parents)
        children: list[list[int]] = [[] for _ in range(n)]
        for i, p in enumerate(tree.parents):
            if p >= i or (p < 0) != (i == 0):
                raise ValueError("cluster tree: clusters must be numbered parents first, the root alone at 0")
            if p >= 0:
                children[p].append(i)
        shape = [0] * n
        for i in range(n - 1, -1, -1):  # clusters are numbered parents first
            shape[i] = self.shapes.intern(tree.geoms[i], tuple(shape[c] for c in children[i]))
        if self.match(0, shape[0]) is None:
            return None
        mapping = [-1] * n
        stack = [(0, 0)]  # (template node, body cluster)
        while stack:
            t, b = stack.pop()
            mapping[b] = t
            stack.extend(zip(self.match(t, shape[b]), children[b]))
        return mapping


@lru_cache(maxsize=16)
def _embedder(template: Template) -> _Embedder:
    return _Embedder(template)


def embed(template: Template, lay: BodyLayout | ClusterTree) -> list[int] | None:
    """Map each cluster of the body to a template node, or None when it does not fit."""
    return _embedder(template)(_tree(lay))


# Where parked geoms sit, in their node's frame: every geom slot of the template gets its own
# point of a 3-mm lattice, so two parked 2-mm boxes never touch (with self-collision, MJX
# evaluates parked-parked pairs when a small body leaves the robot-robot cull short of real
# pairs, and coincident parked boxes, 2 mm deep in each other, filled every contact slot of
# the `max_contacts` cap).  The lattice spans x 0..36 mm, y +-18 mm, z +-6 mm from the node's
# origin: inside servo1 for a hinge node (its origin is the joint; servo1 spans x -11..47 mm,
# y +-25.6 mm, z +-10 mm) and inside the core for the root, so a parked geom's terrain
# contacts are never deeper than its container's.  Unused nodes sit at their parent's origin.
PARKED_LATTICE_STEP = 0.003
_LATTICE_SHAPE = (13, 13, 5)


def parked_position(slot: int) -> np.ndarray:
    i, j, k = np.unravel_index(slot % int(np.prod(_LATTICE_SHAPE)), _LATTICE_SHAPE)
    return PARKED_LATTICE_STEP * np.array([i, j - 6, k - 2], dtype=float)


def template_nodes(template: Template, lay: BodyLayout, mapping: list[int]) -> list[NodeSpec]:
    """NodeSpecs of the template with the body's clusters in place and the rest parked."""
    own = nodes_from_layout(lay)
    hosted = {t: own[c] for c, t in enumerate(mapping)}
    out = []
    first_slot = np.cumsum((0,) + template.geom_slots)
    for t, parent in enumerate(template.parents):
        slots = template.geom_slots[t]
        if t in hosted:
            n = hosted[t]
            geoms = list(n.geoms) + [parked_geom(parked_position(first_slot[t] + k)) for k in range(len(n.geoms), slots)]
            out.append(NodeSpec(parent, n.pos, n.quat, geoms, True, n.touch_pos))
        else:
            geoms = [parked_geom(parked_position(first_slot[t] + k)) for k in range(slots)]
            out.append(NodeSpec(parent, np.zeros(3), np.array([1.0, 0, 0, 0]), geoms, False))
    return out


def hinge_slots(template: Template, mapping: list[int]) -> np.ndarray:
    """[n_body_hinges]: template hinge slot (node - 1) of each body hinge (DFS order)."""
    return np.array([mapping[c] - 1 for c in range(1, len(mapping))], dtype=np.int32)
