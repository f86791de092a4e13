"""UCB maximiser strength against the authors' method (random + L-BFGS-B restarts)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from mjxevo.learn import MaximiserConfig, fit, maximise_ucb, maximise_ucb_batch, ucb

KAPPA = 3.0


def make_posterior(seed, n=25, d=10, d_max=16):
    rng = np.random.default_rng(seed)
    X = np.zeros((30, d_max), np.float32)
    X[:n, :d] = rng.uniform(size=(n, d))
    y = np.zeros(30, np.float32)
    y[:n] = -np.sum((X[:n, :d] - 0.6) ** 2, -1) + 0.1 * np.sin(10 * X[:n, 0])
    obs = np.arange(30) < n
    dim = np.arange(d_max) < d
    return fit(jnp.asarray(X), jnp.asarray(y), jnp.asarray(obs), jnp.asarray(dim)), d


def authors_maximiser(post, d, seed, n_random=10_000, n_restarts=10):
    """10,000 uniform points, then L-BFGS-B from 10 random starts (bayes_opt style).
    Returns (best value, best value of the random points alone)."""
    d_max = post.X.shape[1]
    rng = np.random.default_rng(seed)

    def pad(x):
        return jnp.zeros((d_max,), jnp.float32).at[:d].set(jnp.asarray(x, jnp.float32))

    f = jax.jit(lambda x: ucb(post, pad(x)[None], KAPPA)[0])
    g = jax.jit(jax.grad(lambda x: ucb(post, pad(x)[None], KAPPA)[0]))
    R = rng.uniform(size=(n_random, d)).astype(np.float32)
    vals = np.asarray(jax.jit(lambda q: ucb(post, jnp.pad(q, ((0, 0), (0, d_max - d))), KAPPA))(R))
    best_v = vals.max()
    for x0 in rng.uniform(size=(n_restarts, d)):
        r = minimize(lambda x: -float(f(x)), x0, jac=lambda x: -np.asarray(g(x), np.float64),
                     bounds=[(0, 1)] * d, method="L-BFGS-B")
        best_v = max(best_v, -r.fun)
    return best_v, vals.max()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_maximiser_at_least_as_strong_as_random_plus_lbfgsb(seed):
    """Realistic settings (10k random, 10 refined starts, 10k perturbations)."""
    post, d = make_posterior(seed)
    x, v = jax.jit(lambda k, p: maximise_ucb(k, p, KAPPA, MaximiserConfig()))(
        jax.random.key(seed), post)
    x = np.asarray(x)
    assert np.all(x[d:] == 0) and np.all((x >= 0) & (x <= 1))
    # the reported value is the true UCB at the returned point
    np.testing.assert_allclose(float(ucb(post, jnp.asarray(x)[None], KAPPA)[0]), float(v), rtol=1e-5)
    ref_v, random_only_v = authors_maximiser(post, d, seed)
    scale = float(post.y_scale)
    print(f"ours {float(v):.5f}  random+L-BFGS-B {ref_v:.5f}  random only {random_only_v:.5f}")
    assert float(v) > random_only_v
    assert float(v) >= ref_v - 1e-3 * scale


def test_a_body_of_the_batched_maximiser_is_maximised_on_its_own():
    """`maximise_ucb_batch`: a body's result depends on its own key and posterior alone, bit
    for bit, in a batch of the same shape whose other bodies are replaced (the shape the
    stream keeps for a chunk: `lifetime.chunk_learning`); and what it reports is the UCB of
    its own posterior at the point it returns, inside its own box.  A batch of one shape is
    not compared with single bodies for equality: the maximiser's top-k, accept/reject and
    argmax decisions may flip on rounding that differs with the shape and the instruction
    set (test_learn_bo compares posteriors across shapes, with a float32 tolerance).

    Catches a vmap that mixes bodies: every body maximising with body 0's key or posterior
    (in_axes None), results returned in another body's row."""
    cfg = MaximiserConfig(n_random=512, n_perturb=512, n_refine_starts=4, refine_steps=8,
                          candidate_chunk=256)
    posts = [make_posterior(s, d=d)[0] for s, d in enumerate([10, 4, 7, 12, 2])]  # D_max 16
    keys = jax.random.split(jax.random.key(0), 5)
    batched = jax.jit(lambda k, p: maximise_ucb_batch(k, p, KAPPA, cfg))

    def run(idx):
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[posts[i] for i in idx])
        x, v = batched(keys[np.array(idx)], stacked)
        return np.asarray(x), np.asarray(v)

    xa, va = run([0, 1, 2])
    xb, vb = run([3, 1, 4])  # body 1 kept, its neighbours replaced
    xc, vc = run([0, 4, 2])  # bodies 0 and 2 kept
    np.testing.assert_array_equal(xa[1], xb[1])
    np.testing.assert_array_equal(va[1], vb[1])
    np.testing.assert_array_equal(xa[[0, 2]], xc[[0, 2]])
    np.testing.assert_array_equal(va[[0, 2]], vc[[0, 2]])
    assert not np.array_equal(xa[0], xb[0]) and not np.array_equal(xa[1], xc[1])  # premise
    for i, p in enumerate(posts[:3]):
        d = int(np.asarray(p.dim_mask).sum())
        assert np.all(xa[i, d:] == 0) and np.all((xa[i] >= 0) & (xa[i] <= 1))
        # One float32 UCB evaluation of the same posterior at one point in another shape:
        # rtol 1e-5 as in the test above (values ~1, float32 eps 1.2e-7).
        np.testing.assert_allclose(float(ucb(p, jnp.asarray(xa[i])[None], KAPPA)[0]), va[i], rtol=1e-5)
