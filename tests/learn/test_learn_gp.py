"""Masked GP posterior against exact float64 references and padding invariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxevo.learn import gp

LENGTH_SCALE = 0.2
JITTER = 1e-6


def numpy_posterior(X, y, Xq, length_scale=LENGTH_SCALE, jitter=JITTER):
    """Independent float64 reference (normalize_y, Matern-5/2, jitter on the diagonal)."""
    X, y, Xq = (np.asarray(a, np.float64) for a in (X, y, Xq))
    mean, std = y.mean(), y.std()
    std = std if std > 0 else 1.0
    ys = (y - mean) / std

    def k(A, B):
        r = np.sqrt(((A[:, None, :] - B[None, :, :]) ** 2).sum(-1)) / length_scale
        return (1 + np.sqrt(5) * r + 5 / 3 * r**2) * np.exp(-np.sqrt(5) * r)

    K = k(X, X) + jitter * np.eye(len(X))
    ks = k(Xq, X)
    alpha = np.linalg.solve(K, ys)
    mu = ks @ alpha
    var = 1.0 - np.einsum("qn,qn->q", ks, np.linalg.solve(K, ks.T).T)
    return mu * std + mean, np.maximum(var, 0) * std**2, std


def random_problem(seed, n=20, d=5, q=200):
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(n, d))
    y = np.sin(6 * X[:, 0]) + X[:, 1:].sum(-1) * 3.0 + 10.0  # offset tests de-standardising
    Xq = rng.uniform(size=(q, d))
    # include points at and next to data, where variance is ~0
    Xq = np.concatenate([Xq, X[:5], X[:5] + 1e-3])
    return X, y, Xq


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_float32_posterior_matches_float64_reference(seed):
    X, y, Xq = random_problem(seed)
    post = gp.fit(jnp.asarray(X, jnp.float32), jnp.asarray(y, jnp.float32),
                  jnp.ones(len(X), bool), jnp.ones(X.shape[1], bool), LENGTH_SCALE, JITTER)
    mu, var = gp.predict(post, jnp.asarray(Xq, jnp.float32))
    mu_ref, var_ref, std = numpy_posterior(X, y, Xq)
    # Errors relative to the target scale (std of y) / prior variance (std^2).
    mean_rel_err = np.max(np.abs(np.asarray(mu) - mu_ref)) / std
    var_rel_err = np.max(np.abs(np.asarray(var) - var_ref)) / std**2
    assert mean_rel_err < 1e-3, mean_rel_err
    assert var_rel_err < 1e-3, var_rel_err


def test_float32_fast_matmul_prediction_matches_exact():
    X, y, Xq = random_problem(3)
    post = gp.fit(jnp.asarray(X, jnp.float32), jnp.asarray(y, jnp.float32),
                  jnp.ones(len(X), bool), jnp.ones(X.shape[1], bool), LENGTH_SCALE, JITTER)
    mu_e, var_e = gp.predict(post, jnp.asarray(Xq, jnp.float32), exact=True)
    mu_f, var_f = gp.predict(post, jnp.asarray(Xq, jnp.float32), exact=False)
    std = float(post.y_scale)
    assert np.max(np.abs(np.asarray(mu_e - mu_f))) / std < 2e-3
    assert np.max(np.abs(np.asarray(var_e - var_f))) / std**2 < 2e-3


def test_float64_posterior_matches_sklearn():
    sklearn_gp = pytest.importorskip("sklearn.gaussian_process")
    kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
    X, y, Xq = random_problem(4, n=30, d=7)
    reg = sklearn_gp.GaussianProcessRegressor(
        kernel=kernels.Matern(length_scale=LENGTH_SCALE, length_scale_bounds="fixed", nu=2.5),
        alpha=JITTER, normalize_y=True, optimizer=None).fit(X, y)
    mu_ref, sd_ref = reg.predict(Xq, return_std=True)
    with jax.enable_x64(True):
        post = gp.fit(jnp.asarray(X), jnp.asarray(y), jnp.ones(len(X), bool),
                      jnp.ones(X.shape[1], bool), LENGTH_SCALE, JITTER)
        mu, var = gp.predict(post, jnp.asarray(Xq))
        assert mu.dtype == jnp.float64
        mu, var = np.asarray(mu), np.asarray(var)
    std = y.std()
    assert np.max(np.abs(mu - mu_ref)) / std < 1e-8
    assert np.max(np.abs(var - sd_ref**2)) / std**2 < 1e-8


def test_padding_dimensions_and_observations_do_not_change_posterior():
    rng = np.random.default_rng(5)
    n, d, n_max, d_max = 12, 5, 30, 40
    X, y, Xq = random_problem(5, n=n, d=d, q=100)
    post = gp.fit(jnp.asarray(X, jnp.float32), jnp.asarray(y, jnp.float32),
                  jnp.ones(n, bool), jnp.ones(d, bool), LENGTH_SCALE, JITTER)
    mu, var = gp.predict(post, jnp.asarray(Xq, jnp.float32))

    # Padded buffers filled with garbage (including NaN targets) in the unused slots, and
    # the real observations scattered among the padding rows.
    Xp = rng.uniform(size=(n_max, d_max)) * 7.0
    yp = rng.normal(size=n_max) * 100.0
    yp[::7] = np.nan
    rows = rng.choice(n_max, n, replace=False)
    Xp[rows, :d] = X
    yp[rows] = y
    obs_mask = np.zeros(n_max, bool)
    obs_mask[rows] = True
    dim_mask = np.arange(d_max) < d
    Xqp = rng.uniform(size=(len(Xq), d_max))
    Xqp[:, :d] = Xq
    post_p = gp.fit(jnp.asarray(Xp, jnp.float32), jnp.asarray(yp, jnp.float32),
                    jnp.asarray(obs_mask), jnp.asarray(dim_mask), LENGTH_SCALE, JITTER)
    for exact in (True, False):
        mu_p, var_p = gp.predict(post_p, jnp.asarray(Xqp, jnp.float32), exact=exact)
        scale = float(post.y_scale)
        assert np.all(np.isfinite(mu_p)) and np.all(np.isfinite(var_p))
        tol = 1e-5 if exact else 2e-3
        assert np.max(np.abs(np.asarray(mu_p - mu))) / scale < tol
        assert np.max(np.abs(np.asarray(var_p - var))) / scale**2 < tol


def test_no_observations_gives_prior_and_duplicates_stay_finite():
    d = 3
    X = jnp.zeros((10, d))
    post = gp.fit(X, jnp.zeros(10), jnp.zeros(10, bool), jnp.ones(d, bool))
    mu, var = gp.predict(post, jax.random.uniform(jax.random.key(0), (5, d)))
    np.testing.assert_allclose(mu, 0.0)
    np.testing.assert_allclose(var, 1.0)

    # Near-duplicate inputs: float32 Cholesky with 1e-6 jitter can fail; the jitter
    # fallback must give a finite posterior that still interpolates the data closely.
    base = jax.random.uniform(jax.random.key(1), (1, d))
    Xd = jnp.concatenate([base + 1e-5 * i for i in range(8)] + [jnp.eye(d)[:2] * 0.9])
    yd = jnp.arange(10.0) * 0.01
    post = gp.fit(Xd, yd, jnp.ones(10, bool), jnp.ones(d, bool))
    mu, var = gp.predict(post, Xd)
    assert np.all(np.isfinite(mu)) and np.all(np.isfinite(var))
    assert np.all(np.asarray(var) < 0.05 * float(post.y_scale) ** 2)
