"""BO loop: beats random search, a body's run is its own in any batch, budget 1, non-finite fitness."""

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


def _np_objective(x):
    """Per-row objective in NumPy (row b's value depends on row b alone)."""
    x = np.asarray(x, np.float64)
    return -np.sum((x - 0.37) ** 2 * np.arange(1, x.shape[-1] + 1), axis=-1)


def test_a_body_learns_the_same_whatever_else_is_in_its_batch():
    """What the stream promises (mjxevo.stream, lifetime.chunk_learning): a chunk learns in a
    state of its own fixed size, so a body's run may depend on its row of the state and on
    the state's shape, never on what the other rows hold.  Same shape, same program: equal
    bit for bit, on any instruction set.  (Bodies of batches of other shapes are compared
    one step at a time, with a float32 tolerance, in the next test: BO is not bit-for-bit
    batch-size invariant, and UCB steps amplify rounding, see `mjxevo.learn.bo`.)

    The product's path: the host loop of `propose_jit`/`tell_jit`, as `chunk_learning`.
    Catches a vmapped proposal that mixes bodies (e.g. every body maximising UCB with body
    0's key, or with body 0's data), and results handed to the wrong body (a `tell` that
    stores a neighbour's fitness)."""
    config = BOConfig(budget=8, n_init=2, maximiser=SMALL)
    k = jax.random.split(jax.random.key(7), 6)

    def run(dims, idx):
        return learn.learn(_np_objective, None, learn.dim_mask_for(dims, 5), config, keys=k[np.array(idx)])

    a = run([2, 5, 3], [0, 1, 2])
    b = run([4, 5, 1], [3, 1, 4])  # body 1 kept, its neighbours replaced
    c = run([2, 3, 3], [0, 5, 2])  # bodies 0 and 2 kept, the middle one replaced
    for other, rows in ((b, [1]), (c, [0, 2])):
        for field in ("X", "y", "best_fitness", "best_params"):
            np.testing.assert_array_equal(np.asarray(getattr(a, field))[rows], np.asarray(getattr(other, field))[rows], err_msg=field)
        changed = [r for r in range(3) if r not in rows]
        assert not np.array_equal(np.asarray(a.X)[changed], np.asarray(other.X)[changed])  # premise: the neighbours differ
    assert np.all(np.asarray(a.count) == 8) and np.all(np.asarray(a.X)[0, :, 2:] == 0)


def _matern(A, length_scale):
    r = np.sqrt(((A[:, None, :] - A[None, :, :]) ** 2).sum(-1)) / length_scale
    return (1 + np.sqrt(5) * r + 5 / 3 * r**2) * np.exp(-np.sqrt(5) * r)


_fit = jax.jit(learn.fit, static_argnums=(4, 5))
_predict = jax.jit(learn.predict, static_argnums=2)


def test_a_body_in_a_padded_batch_has_the_posterior_it_has_alone():
    """One step, the same data: the GP posterior that `propose` maximises UCB of
    (`bo.posteriors`) for each body of a padded batch (D_max 5, N_max 8, 6 observations,
    garbage in the queries' padding dimensions) equals the body's posterior alone in tight
    buffers ([6, d], no padding), computed in float64 by an independent reference.

    Batches of different shapes are compared one step at a time, never over a run: their
    float32 rounding differs with the shape and the instruction set, and sequential UCB steps
    amplify it (the test this one replaced compared 8-step runs to 1e-5 and failed on CPUs
    without AVX-512).  The tolerance is float32's: TOL below, next to the error of the body
    alone in float32.

    Catches a vmapped posterior that mixes bodies (body 0's observations used for every
    body), a body's padding dimensions leaking into its distances (exact or matmul form: the
    queries carry garbage there) and its padding observations counted in its fit."""
    from test_learn_gp import LENGTH_SCALE, numpy_posterior

    config = BOConfig(budget=8, n_init=2, length_scale=LENGTH_SCALE, maximiser=SMALL)
    dims = [2, 5, 3]
    state = learn.init(jax.random.key(3), learn.dim_mask_for(dims, 5), config)
    rng = np.random.default_rng(0)
    for _ in range(6):
        x = rng.uniform(size=(3, 5))  # garbage in the padding dimensions: tell masks it out
        state = learn.tell_jit(state, jnp.asarray(x, jnp.float32), jnp.asarray(_np_objective(x * np.asarray(state.dim_mask)) + 3.0, jnp.float32))
    posts = jax.jit(learn.posteriors, static_argnums=1)(state, config)
    X, y = np.asarray(state.X, np.float64), np.asarray(state.y, np.float64)
    queries = rng.uniform(size=(3, 64, 5))
    queries[:, :4, :] = X[:, :4, :] + 1e-3  # next to the data, where variance is ~0
    queries[:, 4:8, :] = X[:, :4, :]  # on it
    garbage = rng.uniform(size=queries.shape)
    # float32 error of the posterior, relative to the targets' std (mean) and its square
    # (variance): a float32 solve errs by about n cond(K) eps32 = 6 x 10 x 6e-8 ~ 4e-6 here
    # (cond(K) <= 10 for these well-spread points, 9.8 at most: asserted), and the matmul distance form
    # (the maximiser's screening) adds ~1e-6 near the data.  Measured <= 5e-6 for the batch
    # and for the body alone under SSE4.2 and AVX2; TOL leaves a factor 20 for other CPUs.
    # The wrong implementations named above are off by far more (see the docstring's list).
    TOL = 1e-4
    for b, d in enumerate(dims):
        mu_ref, var_ref, std = numpy_posterior(X[b, :6, :d], y[b, :6], queries[b, :, :d], LENGTH_SCALE, config.jitter)
        assert np.linalg.cond(_matern(X[b, :6, :d], LENGTH_SCALE)) <= 10.0  # the premise of TOL
        post_b = jax.tree_util.tree_map(lambda a: a[b], posts)
        padded_q = queries[b].copy()
        padded_q[:, d:] = garbage[b, :, d:]
        alone = _fit(jnp.asarray(X[b, :6, :d], jnp.float32), jnp.asarray(y[b, :6], jnp.float32),
                     jnp.ones(6, bool), jnp.ones(d, bool), LENGTH_SCALE, config.jitter)
        for name, post, q in (("batch", post_b, padded_q), ("alone", alone, queries[b, :, :d])):
            for exact in (True, False):  # the maximiser screens with the matmul form
                mu, var = _predict(post, jnp.asarray(q, jnp.float32), exact)
                err_mu = np.max(np.abs(np.asarray(mu) - mu_ref)) / std
                err_var = np.max(np.abs(np.asarray(var) - var_ref)) / std**2
                assert err_mu < TOL and err_var < TOL, (b, name, exact, err_mu, err_var)


def test_fused_loop_takes_the_host_loops_steps():
    """`learn_fused` (one fori_loop) runs the host loop's algorithm: its first sample is the
    Latin hypercube row, each sample's fitness is the objective's at that sample, and each
    UCB sample is what the host loop's step (`propose_jit`) proposes from the fused run's own
    state before it, compared one step at a time.  The two runs are not compared whole: two
    programs round differently (and differently on each instruction set), and sequential
    UCB steps amplify it, as for batches of different shapes.

    The step compares the samples to 1e-4: the two programs run the same operations (the
    samples are bit-equal under SSE4.2, AVX2 and the default ISA, measured), and 1e-4 is
    twice the refinement's smallest step (refine_lr x refine_lr_decay = 5e-5), room for a
    last accept that rounding flips, not for another maximiser run (it moves a sample by
    more than 1e-2).

    Catches a fused loop that proposes from a stale state (it repeats its first sample),
    draws the maximiser's random numbers from other keys than the host loop (a body's key
    folded once more), or stores another fitness than the objective's."""
    config = BOConfig(budget=10, maximiser=SMALL)  # n_init = 1
    mask = learn.dim_mask_for([4, 2], 4)
    fused = learn.learn_fused(_jax_objective, jax.random.key(3), mask, config)
    X, y = np.asarray(fused.X), np.asarray(fused.y)
    assert np.all(np.asarray(fused.count) == 10)
    assert np.all((X >= 0) & (X <= 1)) and np.all(X[1, :, 2:] == 0)
    assert len(np.unique(X[0].round(6), axis=0)) == 10
    np.testing.assert_allclose(y, np.asarray(_jax_objective(jnp.asarray(X))), rtol=1e-5)  # a 4-term float32 sum, another shape
    state = learn.init(jax.random.key(3), mask, config)
    np.testing.assert_array_equal(X[:, 0], state.initial_design[:, 0])
    for t in range(config.budget):
        np.testing.assert_allclose(np.asarray(learn.propose_jit(state, config)), X[:, t], rtol=0, atol=1e-4, err_msg=f"step {t}")
        state = learn.tell_jit(state, jnp.asarray(X[:, t]), jnp.asarray(y[:, t]))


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
