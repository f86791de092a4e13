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


def test_batched_maximiser_matches_single_bodies():
    cfg = MaximiserConfig(n_random=512, n_perturb=512, n_refine_starts=4, refine_steps=8,
                          candidate_chunk=256)
    posts = [make_posterior(s)[0] for s in range(3)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *posts)
    keys = jax.random.split(jax.random.key(0), 3)
    xb, vb = jax.jit(lambda k, p: maximise_ucb_batch(k, p, KAPPA, cfg))(keys, stacked)
    single = jax.jit(lambda k, p: maximise_ucb(k, p, KAPPA, cfg))
    for i, p in enumerate(posts):
        x1, v1 = single(keys[i], p)
        np.testing.assert_allclose(xb[i], x1, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(vb[i], v1, rtol=1e-5)
