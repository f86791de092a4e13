"""BO loop: beats random search, batch == one-by-one, budget 1, non-finite fitness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxevo import learn
from mjxevo.learn import BOConfig, MaximiserConfig

# Small maximiser for tests that are not about optimisation strength.
SMALL = MaximiserConfig(n_random=256, n_perturb=256, n_refine_starts=3, refine_steps=5,
                        candidate_chunk=256)


def neg_branin01(x):
    """Negated Branin on [0,1]^2 (max -0.397887)."""
    x1 = 15.0 * x[..., 0] - 5.0
    x2 = 15.0 * x[..., 1]
    b, c = 5.1 / (4 * np.pi**2), 5.0 / np.pi
    f = (x2 - b * x1**2 + c * x1 - 6.0) ** 2 + 10.0 * (1 - 1 / (8 * np.pi)) * np.cos(x1) + 10.0
    return -f


HART_A = np.array([[10, 3, 17, 3.5, 1.7, 8], [0.05, 10, 17, 0.1, 8, 14],
                   [3, 3.5, 1.7, 10, 17, 8], [17, 8, 0.05, 10, 0.1, 14]])
HART_P = 1e-4 * np.array([[1312, 1696, 5569, 124, 8283, 5886], [2329, 4135, 8307, 3736, 1004, 9991],
                          [2348, 1451, 3522, 2883, 3047, 6650], [4047, 8828, 8732, 5743, 1091, 381]])
HART_ALPHA = np.array([1.0, 1.2, 3.0, 3.2])


def neg_hartmann6(x):
    """Negated Hartmann-6 on [0,1]^6 (max 3.32237)."""
    inner = np.sum(HART_A * (x[..., None, :6] - HART_P) ** 2, axis=-1)
    return np.sum(HART_ALPHA * np.exp(-inner), axis=-1)


def test_bo_beats_random_search_on_branin_and_hartmann6():
    """Budget 30, realistic maximiser, 10 seeds per function; one compile serves both
    functions (2-D and 6-D bodies share D_max = 6 via dim_mask).

    BO's median best over the seeds is compared with the median best of random search
    with the same budget (estimated from 4000 repeats, so the baseline is not noisy).
    With the SPEC's exploratory settings (kappa = 3, fixed length scale 0.2) the margin
    on Branin is modest (its range is dominated by a few huge values), on Hartmann-6 large.
    """
    seeds, budget = 10, 30
    dims = [2] * seeds + [6] * seeds
    mask = learn.dim_mask_for(dims, 6)

    def objective(x):
        return np.concatenate([neg_branin01(x[:seeds, :2]), neg_hartmann6(x[seeds:])])

    config = BOConfig(budget=budget, maximiser=MaximiserConfig(n_random=10_000, n_perturb=10_000))
    res = learn.learn(objective, jax.random.key(42), mask, config)
    best = np.asarray(res.best_fitness)
    # best_fitness is the best evaluated sample
    np.testing.assert_array_equal(best, np.asarray(res.y).max(1))
    np.testing.assert_allclose(objective(np.asarray(res.best_params)), best, rtol=1e-5)
    assert np.all(np.asarray(res.X)[:seeds, :, 2:] == 0)  # padding dims held at 0

    rng = np.random.default_rng(0)
    rand_branin = np.median(neg_branin01(rng.uniform(size=(4000, budget, 2))).max(1))
    rand_hart = np.median(neg_hartmann6(rng.uniform(size=(4000, budget, 6))).max(1))
    bo_branin, bo_hart = np.median(best[:seeds]), np.median(best[seeds:])
    print(f"branin BO {bo_branin:.4f} vs random {rand_branin:.4f}; "
          f"hartmann6 BO {bo_hart:.4f} vs random {rand_hart:.4f}")
    assert bo_branin > rand_branin
    assert bo_hart > rand_hart + 1.0  # random ~1.5, optimum 3.32


def _jax_objective(x):
    return -jnp.sum((x - 0.37) ** 2 * jnp.arange(1, x.shape[-1] + 1), axis=-1)


def test_batch_equals_bodies_one_by_one():
    config = BOConfig(budget=8, n_init=2, maximiser=SMALL)
    mask = learn.dim_mask_for([2, 5, 3], 5)
    keys = jax.random.split(jax.random.key(7), 3)
    batch = learn.learn_fused(_jax_objective, None, mask, config, keys=keys)
    for b in range(3):
        single = learn.learn_fused(_jax_objective, None, mask[b:b + 1], config, keys=keys[b:b + 1])
        np.testing.assert_allclose(single.X[0], batch.X[b], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(single.y[0], batch.y[b], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(single.best_fitness[0], batch.best_fitness[b], rtol=1e-5)


def test_host_loop_matches_fused_loop_and_schedule():
    config = BOConfig(budget=10, maximiser=SMALL)  # n_init = 1
    mask = learn.dim_mask_for([4, 2], 4)
    fused = learn.learn_fused(_jax_objective, jax.random.key(3), mask, config)
    host = learn.learn(lambda x: np.asarray(_jax_objective(jnp.asarray(x))),
                       jax.random.key(3), mask, config)
    np.testing.assert_allclose(host.X, fused.X, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(fused.count) == 10)
    # first sample is the LHS row, all samples distinct and inside the box
    state = learn.init(jax.random.key(3), mask, config)
    np.testing.assert_array_equal(fused.X[:, 0], state.initial_design[:, 0])
    X = np.asarray(fused.X)
    assert np.all((X >= 0) & (X <= 1))
    assert len(np.unique(X[0].round(6), axis=0)) == 10


def test_initial_design_is_latin_hypercube_per_body():
    config = BOConfig(budget=50, maximiser=SMALL)
    assert config.n_init == 5 and BOConfig(budget=30).n_init == 3
    mask = learn.dim_mask_for([5, 40], 40)
    state = learn.init(jax.random.key(0), mask, config)
    rows = []
    for i in range(5):
        x = learn.propose_jit(state, config)
        rows.append(np.asarray(x))
        state = learn.tell_jit(state, x, jnp.zeros(2))
    design = np.stack(rows, 1)  # [batch, 5, 40]
    for b, d in enumerate([5, 40]):
        strata = np.floor(design[b, :, :d] * 5).astype(int)
        for col in strata.T:
            assert sorted(col) == list(range(5))
        assert np.all(design[b, :, d:] == 0)


def test_budget_one_is_one_uniform_sample():
    config = BOConfig(budget=1)
    n_bodies = 4000
    mask = learn.dim_mask_for(np.full(n_bodies, 5), 8)
    res = learn.learn_fused(_jax_objective, jax.random.key(11), mask, config)
    X = np.asarray(res.X)
    assert X.shape == (n_bodies, 1, 8)
    assert np.all(np.asarray(res.count) == 1)
    x = X[:, 0, :5].ravel()
    assert np.all(X[:, 0, 5:] == 0)
    # uniform on [0,1]: Kolmogorov-Smirnov test and moments
    from scipy import stats
    assert stats.kstest(x, "uniform").pvalue > 1e-3
    assert abs(x.mean() - 0.5) < 0.01 and abs(x.var() - 1 / 12) < 0.005
    np.testing.assert_allclose(res.best_fitness, np.asarray(_jax_objective(jnp.asarray(X[:, 0]))), rtol=1e-6)


def test_non_finite_fitness_does_not_poison_the_gp():
    config = BOConfig(budget=8, n_init=2, maximiser=SMALL)
    mask = learn.dim_mask_for([3, 3], 3)
    state = learn.init(jax.random.key(5), mask, config)
    bad = [np.nan, np.inf, -np.inf]
    for i in range(8):
        x = learn.propose_jit(state, config)
        assert np.all(np.isfinite(np.asarray(x)))
        f = np.array(_jax_objective(x))
        f[0] = bad[i % 3] if i % 2 == 0 else f[0]  # body 0 gets NaN/inf every other step
        if i < 3:
            f[1] = np.nan  # body 1 starts with only non-finite values
        state = learn.tell_jit(state, x, jnp.asarray(f))
    y = np.asarray(state.y)
    assert np.all(np.isfinite(y))
    # non-finite values were replaced by the worst finite value observed before them
    assert y[0, 0] == 0.0  # NaN as the first observation -> 0
    assert np.all(y[1, :3] == 0.0)
    assert y[0, 2] == min(y[0, 1], 0.0) or y[0, 2] == y[0, :2].min()
    best = np.asarray(state.best_y)
    assert np.all(np.isfinite(best))
    assert best[0] == y[0, 1::2].max()  # only finite (odd-step) evaluations count
    assert best[1] == y[1, 3:].max()


def test_all_non_finite_gives_minus_inf_best():
    config = BOConfig(budget=4, n_init=1, maximiser=SMALL)
    res = learn.learn_fused(lambda x: jnp.full(x.shape[:1], jnp.nan), jax.random.key(0),
                            learn.dim_mask_for([2], 2), config)
    assert np.isneginf(np.asarray(res.best_fitness)[0])
    np.testing.assert_array_equal(res.best_params[0], res.X[0, 0])
