"""Template embedding, union and the growth policy over simulated evolution (no physics)."""

import numpy as np

from mjxevo.body import random_body
from mjxevo.body.layout import layout
from mjxevo.config import BodyConfig, ControlConfig, EvolveConfig, FitnessConfig, PHYSICS_PRESETS, TerrainConfig
from mjxevo.evolve import initial_population, make_offspring, select_survivors
from mjxevo.sim.templates import template as tm
from mjxevo.sim.backends.mjx_backend import MjxSimulator

BODY = BodyConfig()
GEOM = BODY.geometry


def _check_embedding(t: tm.Template, lay, mapping):
    assert mapping is not None and len(set(mapping)) == len(mapping) and mapping[0] == 0
    for ci, c in enumerate(lay.clusters):
        assert len(c.geoms) <= t.geom_slots[mapping[ci]]
        if c.parent >= 0:
            assert t.parents[mapping[ci]] == mapping[c.parent]


def test_union_hosts_every_body_and_embeddings_respect_the_tree():
    rng = np.random.default_rng(0)
    lays = [layout(random_body(rng, int(rng.integers(1, 20)), 4), GEOM) for _ in range(80)]
    t = tm.union(None, lays)
    assert all(p < i for i, p in enumerate(t.parents))
    for lay in lays:
        _check_embedding(t, lay, tm.embed(t, lay))
    # Far smaller than a universal tree for these sizes, larger than any single body.
    assert max(len(l.clusters) for l in lays) <= t.n_nodes < 60


def test_embed_rejects_bodies_that_do_not_fit():
    rng = np.random.default_rng(1)
    small = layout(random_body(rng, 3, 1), GEOM)
    t = tm.union(None, [small])
    bigger = next(l for l in (layout(random_body(rng, 15, 1), GEOM) for _ in range(50)) if len(l.clusters) > t.n_nodes)
    assert tm.embed(t, bigger) is None
    # Equal unordered trees give identical templates whatever their child order.
    assert tm.union(None, [small]) == tm.union(None, [small, small])


def _simulate(generations, fitness_of, runs=1, seed=0, max_templates=10**6):
    """Template growth over simulated evolution (no physics).  The default cap is off
    (10**6 templates), so the growth count is the policy's own, not the cap's."""
    sim = MjxSimulator(BODY, TerrainConfig("flat"), PHYSICS_PRESETS["fast"], ControlConfig(), FitnessConfig(), batch_size=10 * runs,
                       max_templates=max_templates)
    ec = EvolveConfig()
    rng = np.random.default_rng(seed)
    pops = [initial_population(rng, 50, BODY, 4) for _ in range(runs)]
    fits = [np.array([fitness_of(b, rng) for b in p]) for p in pops]
    fallback = len(sim.fit([b for p in pops for b in p]))
    for _ in range(generations):
        kids = [make_offspring(rng, pops[r], fits[r], BODY, ec) for r in range(runs)]
        fallback += len(sim.fit([o.body for k in kids for o in k], context=[b for p in pops for b in p]))
        for r in range(runs):
            pool = pops[r] + [o.body for o in kids[r]]
            f = np.concatenate([fits[r], [fitness_of(o.body, rng) for o in kids[r]]])
            idx = select_survivors(rng, f, 50, 4)
            pops[r], fits[r] = [pool[i] for i in idx], f[idx]
    return sim, fallback


def test_neutral_evolution_stays_within_the_compile_bound():
    """Without any cap, the growth policy (union with the populations and a look-ahead of 2
    adds) needs few templates over a whole run: measured 6 and 3 for seeds 0 and 1, stated
    bound 8.  Catches a policy that grows only for the bodies that do not fit (no populations,
    no look-ahead: measured 9 for seed 0, and 16 under size pressure below)."""
    sim, fallback = _simulate(495, lambda b, rng: rng.random())
    assert sim.template_growths <= 8
    assert fallback == 0


def test_size_pressure_growth_is_bounded_and_the_cap_counts_fallbacks():
    """Selection for size (fitness = hinges), 150 generations.  Uncapped, the policy itself
    needed 8 / 9 templates (seeds 0 / 1; bound stated here: 12).  With a cap that binds (3),
    the bodies that no longer fit are counted (and simulated by MuJoCo C on the host), never
    silently dropped: fit() returns them, and they are few.  The capped run is 30
    generations: its cap binds at generation 4 and bodies fall back from generation 8 on
    (seed 0, measured; 152 by generation 30), and each generation costs ~0.4 s of Python."""
    sim, fallback = _simulate(150, lambda b, rng: b.n_hinges + rng.random())
    assert sim.template_growths <= 12 and fallback == 0
    capped, fallback = _simulate(30, lambda b, rng: b.n_hinges + rng.random(), max_templates=3)
    assert capped.template_growths == 3
    assert 0 < fallback < 50 + 30 * 10  # the bodies outside the capped template are counted


def test_cluster_tree_from_the_module_tree_equals_the_layouts():
    """`body_cluster_tree` (what template growth reads of the populations) against the
    layout's clusters: catches a numbering of clusters other than the layout's (bodies would
    be embedded into the wrong nodes), or a geom miscounted (a frame, a brick)."""
    rng = np.random.default_rng(5)
    for i in range(200):
        b = random_body(rng, int(rng.integers(1, 31)), 3, geometry=BodyConfig().geometry if i % 2 else None)
        assert tm.body_cluster_tree(b) == tm.cluster_tree(layout(b, BodyConfig().geometry)), b.to_json()


def test_embedding_is_the_same_whatever_was_embedded_before():
    """`embed` keeps its matching per template over subtree shapes, shared by every body
    embedded into it; a body must get the same nodes as into a fresh template object, in
    any order of bodies, and a body that does not fit must say so even when its subtrees
    were matched before.  Catches a memo keyed by too little (geom counts without the
    children, a subtree's size) or by a body's own nodes (ids reused across bodies)."""
    rng = np.random.default_rng(3)
    trees = [tm.body_cluster_tree(random_body(rng, int(rng.integers(1, 25)), 2)) for _ in range(120)]
    t = tm.union(None, trees[:60])
    fresh = []
    for tree in trees:
        alone = tm.Template(tuple(t.parents), tuple(t.geom_slots))  # an equal template: hashed alike, so use a cleared cache
        tm._embedder.cache_clear()
        fresh.append(tm.embed(alone, tree))
    tm._embedder.cache_clear()
    for order in (range(len(trees)), reversed(range(len(trees)))):
        tm._embedder.cache_clear()
        got = {i: tm.embed(t, trees[i]) for i in order}
        assert [got[i] for i in range(len(trees))] == fresh
    assert all(m is not None for m in fresh[:60]) and any(m is None for m in fresh[60:])
    for tree, m in zip(trees, fresh):
        if m is not None:
            assert len(set(m)) == len(m) and m[0] == 0
            assert all(tree.geoms[c] <= t.geom_slots[m[c]] for c in range(len(m)))
            assert all(t.parents[m[c]] == m[p] for c, p in enumerate(tree.parents) if p >= 0)
