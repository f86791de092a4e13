"""Invariants and statistics of the evolutionary operators (mjxevo.evolve)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mjxevo.body.genotype import CORE_FACES, HINGE, Body, add_random_module, random_body
from mjxevo.config import BodyConfig, EvolveConfig
from mjxevo.evolve import (
    crossover,
    crossover_with_bounds,
    initial_population,
    make_offspring,
    mutate,
    mutate_controller_genes,
    select_parent_pairs,
    select_survivors,
    tournament,
)

N_DRAWS = 500
BODY = BodyConfig()
EVOLVE = EvolveConfig()


def _random_pair(rng, n_controllers=4, lo=1, hi=20):
    a = random_body(rng, int(rng.integers(lo, hi + 1)), n_controllers)
    b = random_body(rng, int(rng.integers(lo, hi + 1)), n_controllers)
    return a, b


def _cells_unique(body: Body) -> bool:
    cells = body.cells()
    return len(cells) == len(set(cells))


def _is_pruned_copy(sub, src, root=False) -> bool:
    if sub.type != src.type or sub.controller != src.controller or (not root and sub.rotation != src.rotation):
        return False
    return all(f in src.children and _is_pruned_copy(c, src.children[f]) for f, c in sub.children.items())


def _face_json(body: Body, face: str):
    sub = body.core.children.get(face)
    return None if sub is None else sub.to_dict()


# ---- initial population -------------------------------------------------------------


def test_initial_population_sizes_and_validity():
    rng = np.random.default_rng(1)
    pop = initial_population(rng, 2000, BODY, n_controllers=8)
    sizes = np.array([b.n_modules for b in pop])
    assert sizes.min() == BODY.initial_modules_min and sizes.max() == BODY.initial_modules_max
    counts = np.bincount(sizes)[BODY.initial_modules_min :]
    expected = len(pop) / len(counts)
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))  # roughly uniform
    for b in pop:
        assert b.is_valid(BODY.max_modules) and _cells_unique(b)
        assert b.controller_genes.shape == (8, 5)
    kinds = [m.type for b in pop for m in list(b.modules())[1:]]
    assert abs(np.mean([k == "brick" for k in kinds]) - BODY.brick_probability) < 0.03


# ---- crossover ------------------------------------------------------------------------


def test_crossover_invariants():
    rng = np.random.default_rng(2)
    swapped_any = False
    for _ in range(N_DRAWS):
        a, b = _random_pair(rng)
        a_json, b_json = a.to_json(), b.to_json()
        (ca, cb), hits = crossover_with_bounds(rng, a, b, BODY.max_modules)
        assert a.to_json() == a_json and b.to_json() == b_json  # parents untouched
        for child in (ca, cb):
            assert child.is_valid(BODY.max_modules) and _cells_unique(child)
            assert Body.from_json(child.to_json()).to_json() == child.to_json()
        # Exactly the subtrees at one core face differ from the receiving parent.
        diff_a = [f for f in CORE_FACES if _face_json(ca, f) != _face_json(a, f)]
        diff_b = [f for f in CORE_FACES if _face_json(cb, f) != _face_json(b, f)]
        assert len(set(diff_a) | set(diff_b)) <= 1
        for face in set(diff_a) | set(diff_b):
            swapped_any = True
            for child, donor in ((ca, b), (cb, a)):
                sub, src = child.core.children.get(face), donor.core.children.get(face)
                if src is None:
                    assert sub is None
                elif sub is not None:
                    # Its subtree is a (possibly pruned) copy of the donor's, root rotation re-drawn.
                    assert _is_pruned_copy(sub, src, root=True)
        # Controller genes: every row comes from one parent, and the two children take opposite rows.
        for r in range(a.n_controllers):
            ra, rb = ca.controller_genes[r], cb.controller_genes[r]
            assert (np.array_equal(ra, a.controller_genes[r]) and np.array_equal(rb, b.controller_genes[r])) or (
                np.array_equal(ra, b.controller_genes[r]) and np.array_equal(rb, a.controller_genes[r])
            )
    assert swapped_any


def test_crossover_gene_swap_is_uniform():
    rng = np.random.default_rng(3)
    swaps = []
    for _ in range(N_DRAWS):
        a, b = _random_pair(rng, n_controllers=8, hi=6)
        ca, _ = crossover(rng, a, b)
        swaps.extend(not np.array_equal(ca.controller_genes[r], a.controller_genes[r]) for r in range(8))
    assert abs(np.mean(swaps) - 0.5) < 0.03


def test_crossover_root_rotation_redrawn_uniformly():
    rng = np.random.default_rng(4)
    rotations = []
    for _ in range(N_DRAWS):
        a, b = _random_pair(rng, lo=8, hi=15)
        (ca, _), _ = crossover_with_bounds(rng, a, b)
        for f in CORE_FACES:
            if _face_json(ca, f) != _face_json(a, f) and f in ca.core.children:
                rotations.append(ca.core.children[f].rotation)
    counts = np.bincount(rotations, minlength=4)
    assert len(rotations) > 100 and np.all(np.abs(counts / len(rotations) - 0.25) < 0.06)


def test_crossover_respects_size_bound_and_reports_it():
    rng = np.random.default_rng(5)
    bound = 12
    n_hits = 0
    for _ in range(N_DRAWS):
        a = random_body(rng, int(rng.integers(8, bound + 1)), 2)
        b = random_body(rng, int(rng.integers(8, bound + 1)), 2)
        (ca, cb), hits = crossover_with_bounds(rng, a, b, bound)
        for child, hit in zip((ca, cb), hits):
            assert child.is_valid(bound)
            if hit:
                assert child.n_modules == bound  # trimmed only as far as needed
        n_hits += sum(hits)
    assert n_hits > 0


def test_crossover_overlap_is_pruned_not_left():
    # A dense body on every face makes transplants collide often; children stay valid.
    rng = np.random.default_rng(6)
    pruned = 0
    for _ in range(200):
        a, b = _random_pair(rng, lo=20, hi=30)
        (ca, cb), _ = crossover_with_bounds(rng, a, b, None)
        assert ca.is_valid() and cb.is_valid()
        pruned += (ca.n_modules + cb.n_modules) < (a.n_modules + b.n_modules)
    assert pruned > 0


def test_crossover_mismatched_controller_counts_rejected():
    rng = np.random.default_rng(7)
    with pytest.raises(ValueError):
        crossover(rng, random_body(rng, 5, 1), random_body(rng, 5, 4))


# ---- mutation -------------------------------------------------------------------------


def test_mutate_invariants():
    rng = np.random.default_rng(8)
    names = []
    for _ in range(N_DRAWS):
        body = random_body(rng, int(rng.integers(1, BODY.max_modules + 1)), 4, geometry=BODY.geometry)
        before = body.to_json()
        child, name, hit = mutate(rng, body, BODY, EVOLVE)
        names.append(name)
        assert body.to_json() == before  # input never modified
        assert child is not body and child.core is not body.core
        assert child.is_valid(BODY.max_modules, BODY.geometry) and child.core.type == "core"
        assert all(0 <= m.controller < 4 for m in child.modules() if m.type == HINGE)
        if name == "add":
            # +1 unless at the bound or no add is possible (no free cell, or every add would
            # interpenetrate the body: add_random_module says False only then).
            possible = add_random_module(body.copy(), np.random.default_rng(0), BODY.brick_probability, BODY.geometry)
            assert child.n_modules == body.n_modules + (0 if hit or not possible else 1)
            assert hit == (body.n_modules >= BODY.max_modules)
        elif name == "remove":
            assert not hit
            assert child.n_modules == 1 if body.n_modules == 1 else child.n_modules < body.n_modules
            # The remaining modules are a subtree-closed subset: one subtree removed.
            removed = body.n_modules - child.n_modules
            assert removed >= (1 if body.n_modules > 1 else 0)
        elif name == "switch":
            assert child.structure_key() == body.structure_key() and not hit
        else:
            assert child.to_json() == before and not hit
        assert Body.from_json(child.to_json()).to_json() == child.to_json()
    freq = {n: names.count(n) / len(names) for n in ("add", "remove", "switch", "none")}
    assert abs(freq["add"] - 0.2) < 0.06 and abs(freq["remove"] - 0.2) < 0.06
    assert abs(freq["switch"] - 0.2) < 0.06 and abs(freq["none"] - 0.4) < 0.07


def test_remove_never_removes_core_and_bound_hit_on_add():
    rng = np.random.default_rng(9)
    only_remove = dataclasses.replace(EVOLVE, p_add=0.0, p_remove=1.0, p_switch=0.0)
    core_only = random_body(rng, 1, 1)
    for _ in range(20):
        child, name, _ = mutate(rng, core_only, BODY, only_remove)
        assert name == "remove" and child.n_modules == 1 and child.core.type == "core"
    only_add = dataclasses.replace(EVOLVE, p_add=1.0)
    small = dataclasses.replace(BODY, max_modules=6)
    full = random_body(rng, 6, 1)
    child, name, hit = mutate(rng, full, small, only_add)
    assert name == "add" and hit and child.n_modules == 6
    child, name, hit = mutate(rng, random_body(rng, 5, 1), small, only_add)
    assert name == "add" and not hit and child.n_modules == 6


def test_switch_redraw_probability():
    rng = np.random.default_rng(10)
    only_switch = dataclasses.replace(EVOLVE, p_add=0.0, p_remove=0.0, p_switch=1.0)
    changed = total = 0
    n_c = 8
    for _ in range(300):
        body = random_body(rng, 15, n_c)
        child, name, _ = mutate(rng, body, BODY, only_switch)
        before = [p.module.controller for p in body.hinges()]
        after = [p.module.controller for p in child.hinges()]
        changed += sum(x != y for x, y in zip(before, after))
        total += len(before)
    # P(changed) = p_redraw * (1 - 1/C)
    expected = EVOLVE.switch_redraw_probability * (1 - 1 / n_c)
    assert abs(changed / total - expected) < 0.03


def test_mutate_controller_genes():
    rng = np.random.default_rng(11)
    genes = rng.random((8, 5))
    new = mutate_controller_genes(rng, genes, 0.1)
    assert new.shape == genes.shape and not np.array_equal(new, genes)
    assert new.min() >= 0 and new.max() <= 1
    big = mutate_controller_genes(rng, np.full((2000, 5), 0.5), 0.1)
    assert abs(big.std() - 0.1) < 0.01
    body = random_body(rng, 6, 8)
    child, _, _ = mutate(rng, body, BODY, EVOLVE, mutate_genes=True)
    assert not np.array_equal(child.controller_genes, body.controller_genes)


# ---- selection ------------------------------------------------------------------------


def test_tournament_winner_distribution_matches_analytic():
    from scipy.stats import chi2

    rng = np.random.default_rng(12)
    n, k, draws = 12, 4, 40_000
    fitness = rng.permutation(n).astype(float)  # distinct values, rank 1 = n - 1
    rank_of = {int(i): n - int(fitness[i]) for i in range(n)}  # 1 = best
    wins = np.zeros(n)
    for _ in range(draws):
        wins[rank_of[tournament(rng, fitness, k)] - 1] += 1
    r = np.arange(1, n + 1)
    p = ((n - r + 1.0) ** k - (n - r) ** k) / n**k
    assert abs(p.sum() - 1) < 1e-12
    stat = ((wins - draws * p) ** 2 / (draws * p)).sum()
    assert stat < chi2.ppf(0.999, n - 1), (stat, wins, draws * p)


def test_tournament_ties_first_drawn_and_nan_lowest_and_candidates():
    fitness = np.array([1.0, 1.0, 1.0, 1.0])
    rng = np.random.default_rng(13)
    for _ in range(50):
        # Replay the same stream to see which participant was drawn first.
        rng2 = np.random.default_rng()
        rng2.bit_generator.state = rng.bit_generator.state
        participants = rng2.integers(4, size=3)
        assert tournament(rng, fitness, 3) == participants[0]
    nan_fit = np.array([np.nan, 0.0])
    assert all(tournament(np.random.default_rng(s), nan_fit, 8) == 1 for s in range(20))
    cands = [2, 5]
    wins = {tournament(np.random.default_rng(s), np.arange(8.0), 3, cands) for s in range(50)}
    assert wins <= set(cands)


def test_select_survivors_unique_and_biased():
    rng = np.random.default_rng(14)
    fitness = rng.random(60)
    kept_best = 0
    for _ in range(200):
        s = select_survivors(rng, fitness, 50, k=4)
        assert len(s) == 50 and len(set(s.tolist())) == 50 and s.min() >= 0 and s.max() < 60
        kept_best += int(np.argmax(fitness)) in s
    # The best wins whenever it is drawn; it is lost only if never drawn (p ~ (10/60)^4).
    assert kept_best >= 195
    worst_kept = np.mean([int(np.argmin(fitness)) in select_survivors(rng, fitness, 50, 4) for _ in range(200)])
    assert worst_kept < 50 / 60  # selection pressure: below the neutral rate
    with pytest.raises(ValueError):
        select_survivors(rng, fitness, 61)


def test_survivors_draw_as_one_tournament_per_choice():
    """select_survivors (which ranks once and reuses it) against chaining the public
    `tournament` as the SPEC describes: the same winners from the same stream,
    with ties and NaN in the fitness.  Catches a pool whose order changes after a removal
    (another index drawn for the same number), a ranking that puts NaN first."""
    def survivors(rng, fitness, n, k):
        remaining, chosen = list(range(len(fitness))), []
        for _ in range(n):
            chosen.append(tournament(rng, fitness, k, remaining))
            remaining.remove(chosen[-1])
        return chosen

    for seed in range(30):
        fitness = np.random.default_rng(seed).integers(0, 6, 60).astype(float)  # many ties
        fitness[::7] = np.nan
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        assert select_survivors(a, fitness, 50, 4).tolist() == survivors(b, fitness, 50, 4)
        assert a.random() == b.random()  # the same number of draws


def test_select_parent_pairs_distinct():
    rng = np.random.default_rng(15)
    for _ in range(200):
        fitness = rng.random(50)
        pairs = select_parent_pairs(rng, fitness, 5, 4)
        assert len(pairs) == 5
        assert all(i != j for i, j in pairs)
        assert len({frozenset(p) for p in pairs}) == 5


def test_select_parent_pairs_degenerate_populations_terminate():
    rng = np.random.default_rng(16)
    # Three individuals: exactly three distinct pairs exist; asking for 3 must give all of them.
    pairs = select_parent_pairs(rng, np.array([0.0, 1.0, 2.0]), 3, 4, max_attempts=5)
    assert {frozenset(p) for p in pairs} == {frozenset((0, 1)), frozenset((0, 2)), frozenset((1, 2))}
    # One dominant individual and k large: rejection fails often, the fallback completes.
    pairs = select_parent_pairs(rng, np.array([10.0, 0.0, 0.0, 0.0]), 3, 50, max_attempts=3)
    assert len({frozenset(p) for p in pairs}) == 3 and all(i != j for i, j in pairs)
    # More pairs than exist: repeats, but still never a self-pair.
    pairs = select_parent_pairs(rng, np.array([1.0, 2.0]), 4, 4)
    assert pairs and all(set(p) == {0, 1} for p in pairs)
    with pytest.raises(ValueError):
        select_parent_pairs(rng, np.array([1.0]), 1, 4)


# ---- offspring ------------------------------------------------------------------------


def _generation(seed: int, n_controllers: int = 4):
    rng = np.random.default_rng(seed)
    pop = initial_population(rng, EVOLVE.population, BODY, n_controllers)
    fitness = rng.random(len(pop))
    return pop, fitness, make_offspring(rng, pop, fitness, BODY, EVOLVE)


def test_make_offspring_structure_and_json():
    for seed in range(30):
        pop, fitness, off = _generation(seed)
        assert len(off) == EVOLVE.offspring
        parents = [o.parents for o in off]
        assert parents[0::2] == parents[1::2]  # two children per pair
        assert len({frozenset(p) for p in parents[0::2]}) == EVOLVE.offspring // 2
        for o in off:
            i, j = o.parents
            assert i != j and 0 <= i < len(pop) and 0 <= j < len(pop)
            assert o.mutation in ("add", "remove", "switch", "none")
            assert o.body.is_valid(BODY.max_modules)
            assert Body.from_json(o.body.to_json()).to_json() == o.body.to_json()


def test_make_offspring_deterministic_and_seed_sensitive():
    a = [o.body.to_json() for o in _generation(123)[2]]
    b = [o.body.to_json() for o in _generation(123)[2]]
    c = [o.body.to_json() for o in _generation(124)[2]]
    assert a == b
    assert a != c


def test_evolution_loop_keeps_bound_under_size_pressure():
    # Fitness = size: bodies grow to the bound; every offspring stays valid and hits are reported.
    rng = np.random.default_rng(17)
    cfg = dataclasses.replace(BODY, max_modules=14)
    pop = initial_population(rng, 20, cfg, 2)
    hits = 0
    for _ in range(40):
        fit = np.array([b.n_modules for b in pop], dtype=float)
        off = make_offspring(rng, pop, fit, cfg, dataclasses.replace(EVOLVE, population=20))
        hits += sum(o.bound_hit for o in off)
        allb = pop + [o.body for o in off]
        fit_all = np.array([b.n_modules for b in allb], dtype=float)
        pop = [allb[i] for i in select_survivors(rng, fit_all, 20, 4)]
        assert all(b.is_valid(cfg.max_modules) for b in pop)
    assert hits > 0
    assert max(b.n_modules for b in pop) == cfg.max_modules
