"""Matern-5/2 Gaussian process over fixed-size masked buffers.

Every body in a generation has its own number of observations (0..budget) and its own
search-space dimension (5k, k = 1..8).  To run all of them in ONE compiled, vmapped
computation, each body's data lives in buffers of the same static shape:

    X        [N_max, D_max]   observation inputs (rows past the body's count are padding)
    y        [N_max]          observation targets
    obs_mask [N_max] bool     which rows are real observations
    dim_mask [D_max] bool     which input dimensions are real

Padding never changes the posterior:
  * padding dimensions are multiplied out of every distance, so their values are irrelevant;
  * padding observations get an identity row/column in the kernel matrix and a zero target,
    so the Cholesky factor is block-diagonal (real block, identity block) and their cross
    covariance with query points is zeroed: they contribute exactly nothing.

Targets are standardised like sklearn's ``normalize_y=True`` (population std, a std of
(numerically) zero becomes 1).  The GP is noise-free; only ``jitter`` is added to the
diagonal of the standardised kernel because float32 Cholesky needs it.  If the factor still
fails (near-duplicate inputs, which the UCB maximiser's local perturbations can produce),
it is retried with jitter * 100 and jitter * 10^4 -- all three factorisations are computed
and the first finite one is selected, which keeps the code branch-free under vmap (N_max is
<= 50, so the extra factorisations are cheap next to acquisition maximisation).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from mjxevo.linalg import cholesky_lower  # plain jnp, not LAPACK: see mjxevo/linalg.py

SQRT5 = math.sqrt(5.0)
# Jitter multipliers tried in order when the Cholesky factor is not finite.
JITTER_FALLBACK_FACTORS = (1.0, 1e2, 1e4)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GPPosterior:
    """Everything needed to predict at new points (one body; vmap for many).

    ``alpha = K^-1 y_standardised`` and ``chol_inv = L^-1`` (L the lower Cholesky factor of
    K) are precomputed so that prediction is two matrix products -- fast on GPUs, and the
    variance ``1 - |L^-1 k*|^2`` stays the numerically safe form.
    """

    X: jax.Array  # [N_max, D_max]
    obs_mask: jax.Array  # [N_max] bool
    dim_mask: jax.Array  # [D_max] bool
    alpha: jax.Array  # [N_max]
    chol_inv: jax.Array  # [N_max, N_max]
    y_mean: jax.Array  # [] original-units mean of the observed targets
    y_scale: jax.Array  # [] original-units std of the observed targets (1 if degenerate)
    jitter_used: jax.Array  # [] the diagonal jitter that gave a finite Cholesky factor
    length_scale: float = dataclasses.field(metadata=dict(static=True), default=0.2)


def matern52(r: jax.Array) -> jax.Array:
    """Matern nu=5/2 correlation as a function of the scaled distance r = |x - x'| / l."""
    sr = SQRT5 * r
    return (1.0 + sr + (5.0 / 3.0) * r * r) * jnp.exp(-sr)


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a zero (not NaN/inf) gradient at 0: query points may coincide with data."""
    positive = x > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def masked_sq_dist(A: jax.Array, B: jax.Array, dim_mask: jax.Array) -> jax.Array:
    """Exact squared distances [len(A), len(B)] over the real dimensions only."""
    diff = (A[:, None, :] - B[None, :, :]) * dim_mask.astype(A.dtype)
    return jnp.sum(diff * diff, axis=-1)


def masked_sq_dist_matmul(
    A: jax.Array, B: jax.Array, dim_mask: jax.Array, centre: jax.Array
) -> jax.Array:
    """Squared distances via |a|^2 + |b|^2 - 2 a.b (one matmul; no [Q, N, D] temporary).

    Coordinates are shifted by ``centre`` first: the cancellation error of this form grows
    with |a|^2, so centring at the region of interest (e.g. the point being perturbed)
    keeps distances between nearby points accurate in float32.
    """
    m = dim_mask.astype(A.dtype)
    a = (A - centre) * m
    b = (B - centre) * m
    d2 = jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * (a @ b.T)
    return jnp.maximum(d2, 0.0)


def standardise(y: jax.Array, obs_mask: jax.Array):
    """Masked mean/std like sklearn normalize_y (ddof=0; std ~ 0 -> 1)."""
    m = obs_mask.astype(y.dtype)
    n = jnp.maximum(jnp.sum(m), 1.0)
    mean = jnp.sum(y * m) / n
    var = jnp.sum(m * (y - mean) ** 2) / n
    std = jnp.sqrt(var)
    eps = jnp.finfo(y.dtype).eps
    degenerate = std <= 10.0 * eps * jnp.maximum(jnp.abs(mean), 1.0)
    std = jnp.where(degenerate, 1.0, std)
    return mean, std


def fit(
    X: jax.Array,
    y: jax.Array,
    obs_mask: jax.Array,
    dim_mask: jax.Array,
    length_scale: float = 0.2,
    jitter: float = 1e-6,
) -> GPPosterior:
    """Condition the GP on the masked observations of one body."""
    dtype = X.dtype
    obs = obs_mask.astype(bool)
    y = jnp.where(obs, y, 0.0).astype(dtype)  # padding targets may hold anything (NaN too)
    y_mean, y_scale = standardise(y, obs)
    y_std = jnp.where(obs, (y - y_mean) / y_scale, 0.0)

    corr = matern52(_safe_sqrt(masked_sq_dist(X, X, dim_mask)) / length_scale)
    both = obs[:, None] & obs[None, :]
    corr = jnp.where(both, corr, 0.0)
    eye = jnp.eye(X.shape[0], dtype=dtype)

    chol = None
    jitter_used = None
    for factor in JITTER_FALLBACK_FACTORS:
        j = jnp.asarray(jitter * factor, dtype)
        # Real observations: correlation + jitter; padding: exactly the identity.
        K = corr + eye * jnp.where(obs, j, 1.0)[:, None]
        L = cholesky_lower(K)
        ok = jnp.all(jnp.isfinite(L))
        if chol is None:
            chol, jitter_used, found = L, j, ok
        else:
            take = (~found) & ok
            chol = jnp.where(take, L, chol)
            jitter_used = jnp.where(take, j, jitter_used)
            found = found | ok

    chol_inv = solve_triangular(chol, eye, lower=True)
    # Two triangular solves (rather than chol_inv products) for a more accurate alpha.
    tmp = solve_triangular(chol, y_std, lower=True)
    alpha = solve_triangular(chol.T, tmp, lower=False)
    return GPPosterior(
        X=X,
        obs_mask=obs,
        dim_mask=dim_mask.astype(bool),
        alpha=alpha,
        chol_inv=chol_inv,
        y_mean=y_mean,
        y_scale=y_scale,
        jitter_used=jitter_used,
        length_scale=length_scale,
    )


def _cross_corr(post: GPPosterior, Xq: jax.Array, exact: bool, centre) -> jax.Array:
    if exact:
        d2 = masked_sq_dist(Xq, post.X, post.dim_mask)
    else:
        if centre is None:
            centre = jnp.full((Xq.shape[-1],), 0.5, Xq.dtype)
        d2 = masked_sq_dist_matmul(Xq, post.X, post.dim_mask, centre)
    k = matern52(_safe_sqrt(d2) / post.length_scale)
    return jnp.where(post.obs_mask[None, :], k, 0.0)


def predict_standardised(
    post: GPPosterior, Xq: jax.Array, exact: bool = True, centre=None
):
    """Posterior mean and variance in standardised target units at Xq [Q, D_max].

    ``exact=True`` forms differences explicitly ([Q, N, D] temporary, exact distances);
    ``exact=False`` uses one matmul per query block (see masked_sq_dist_matmul).
    """
    ks = _cross_corr(post, Xq, exact, centre)  # [Q, N]
    mean = ks @ post.alpha
    v = ks @ post.chol_inv.T  # rows are L^-1 k*
    var = jnp.maximum(1.0 - jnp.sum(v * v, axis=-1), 0.0)
    return mean, var


def predict(post: GPPosterior, Xq: jax.Array, exact: bool = True, centre=None):
    """Posterior mean and variance in ORIGINAL target units at Xq [Q, D_max]."""
    mean_s, var_s = predict_standardised(post, Xq, exact, centre)
    return mean_s * post.y_scale + post.y_mean, var_s * post.y_scale**2


def safe_sqrt(x: jax.Array) -> jax.Array:
    """Public alias: sigma = safe_sqrt(variance) has finite gradients at variance 0."""
    return _safe_sqrt(x)
