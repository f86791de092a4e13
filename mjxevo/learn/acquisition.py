"""Upper confidence bound acquisition and its batched maximiser.

The authors maximised UCB with 10,000 uniform random points + 10 L-BFGS-B restarts, then
10,000 N(0, 0.001) perturbations of the best point found.  Ours, per body (vmap over bodies):

1. screening: ``n_random`` uniform points, scored in chunks of ``candidate_chunk`` with the
   matmul distance form (bounded memory: batch x chunk x N_max floats), keeping the top
   ``n_refine_starts``;
2. refinement: ``refine_steps`` of projected, normalised gradient ascent (jax.grad of UCB,
   exact distances) from each of those starts, step size decaying geometrically from
   ``refine_lr`` to ``refine_lr * refine_lr_decay``; each start keeps the best point seen on
   its path, so refinement can never make a start worse (stands in for L-BFGS-B restarts);
3. perturbation: ``n_perturb`` points ``clip(x_best + perturb_std * N(0, I), 0, 1)`` around
   the best refined point (centred matmul distances, accurate for nearby points);
4. the refined starts and the top perturbations are re-scored with exact distances and the
   best is returned.

``perturb_std`` defaults to 0.001: the authors wrote N(0, 0.001) with numpy's
``normal(loc, scale)``, whose second argument is a standard deviation.

Padding dimensions of every candidate are held at 0 (they are masked out of distances
anyway, so the value is irrelevant; 0 keeps outputs clean).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from mjxevo.learn import gp as gp_lib


@dataclasses.dataclass(frozen=True)
class MaximiserConfig:
    n_random: int = 10_000
    n_perturb: int = 10_000
    perturb_std: float = 0.001
    n_refine_starts: int = 10
    refine_steps: int = 30
    refine_lr: float = 0.05
    refine_lr_decay: float = 0.01  # final step = refine_lr * refine_lr_decay
    n_perturb_keep: int = 4  # top perturbations re-scored exactly
    candidate_chunk: int = 2_000  # memory bound for screening / perturbation scoring


def ucb_from_moments(mean, var, kappa):
    return mean + kappa * gp_lib.safe_sqrt(var)


def ucb(post: gp_lib.GPPosterior, Xq: jax.Array, kappa: float = 3.0, exact: bool = True,
        centre=None) -> jax.Array:
    """UCB = mu + kappa * sigma in ORIGINAL target units at Xq [Q, D_max] -> [Q]."""
    mean, var = gp_lib.predict(post, Xq, exact=exact, centre=centre)
    return ucb_from_moments(mean, var, kappa)


def _score_chunks(post, sample_chunk, n_total, chunk, keep, kappa, centre, key, dim):
    """Draw and score n_total candidates chunk by chunk; return the top `keep` (x, value).

    The number drawn is rounded up to a whole number of chunks.
    """
    chunk = max(1, min(chunk, n_total))
    n_chunks = math.ceil(n_total / chunk)
    keep = min(keep, chunk)
    dtype = post.X.dtype

    def body(carry, i):
        best_x, best_v = carry
        cand = sample_chunk(jax.random.fold_in(key, i), chunk)
        vals = ucb(post, cand, kappa, exact=False, centre=centre)
        vals = jnp.where(jnp.isfinite(vals), vals, -jnp.inf)
        all_v = jnp.concatenate([best_v, vals])
        all_x = jnp.concatenate([best_x, cand])
        top_v, idx = jax.lax.top_k(all_v, keep)
        return (all_x[idx], top_v), None

    init = (jnp.zeros((keep, dim), dtype), jnp.full((keep,), -jnp.inf, dtype))
    (best_x, best_v), _ = jax.lax.scan(body, init, jnp.arange(n_chunks))
    return best_x, best_v


def _refine(post, starts, kappa, cfg: MaximiserConfig):
    """Projected normalised gradient ascent; each start keeps its best point on the path."""
    mask = post.dim_mask.astype(starts.dtype)

    def ucb_single(x):
        return ucb(post, x[None, :], kappa, exact=True)[0]

    value_and_grad = jax.vmap(jax.value_and_grad(ucb_single))
    steps = cfg.refine_steps
    if steps <= 0:
        return starts, jax.vmap(ucb_single)(starts)
    decay = cfg.refine_lr_decay ** (1.0 / max(steps - 1, 1))

    def body(carry, t):
        x, best_x, best_v = carry
        v, g = value_and_grad(x)
        improved = v > best_v
        best_x = jnp.where(improved[:, None], x, best_x)
        best_v = jnp.where(improved, v, best_v)
        g = jnp.where(jnp.isfinite(g), g, 0.0) * mask
        norm = jnp.linalg.norm(g, axis=-1, keepdims=True)
        lr = cfg.refine_lr * decay**t
        x = jnp.clip(x + lr * g / (norm + 1e-12), 0.0, 1.0) * mask
        return (x, best_x, best_v), None

    init_v = jnp.full((starts.shape[0],), -jnp.inf, starts.dtype)
    (x, best_x, best_v), _ = jax.lax.scan(
        body, (starts, starts, init_v), jnp.arange(steps, dtype=starts.dtype)
    )
    # The point after the final step has not been scored yet.
    v = jax.vmap(ucb_single)(x)
    improved = v > best_v
    return jnp.where(improved[:, None], x, best_x), jnp.where(improved, v, best_v)


def maximise_ucb(key: jax.Array, post: gp_lib.GPPosterior, kappa: float = 3.0,
                 cfg: MaximiserConfig = MaximiserConfig()):
    """Maximise UCB for ONE body.  Returns (x_best [D_max], ucb_best [])."""
    dim = post.X.shape[-1]
    dtype = post.X.dtype
    mask = post.dim_mask.astype(dtype)
    random_key, perturb_key = jax.random.split(key)

    def uniform_chunk(k, n):
        return jax.random.uniform(k, (n, dim), dtype) * mask

    n_starts = max(1, cfg.n_refine_starts)
    starts, _ = _score_chunks(post, uniform_chunk, max(cfg.n_random, n_starts),
                              cfg.candidate_chunk, n_starts, kappa,
                              jnp.full((dim,), 0.5, dtype), random_key, dim)
    refined_x, refined_v = _refine(post, starts, kappa, cfg)
    centre = refined_x[jnp.argmax(refined_v)]

    shortlist = refined_x
    if cfg.n_perturb > 0:
        def perturb_chunk(k, n):
            noise = cfg.perturb_std * jax.random.normal(k, (n, dim), dtype)
            return jnp.clip(centre + noise, 0.0, 1.0) * mask

        pert_x, _ = _score_chunks(post, perturb_chunk, cfg.n_perturb, cfg.candidate_chunk,
                                  max(1, cfg.n_perturb_keep), kappa, centre, perturb_key, dim)
        shortlist = jnp.concatenate([shortlist, pert_x])
    # Exact re-scoring so the choice does not depend on matmul rounding.
    vals = ucb(post, shortlist, kappa, exact=True)
    vals = jnp.where(jnp.isfinite(vals), vals, -jnp.inf)
    best = jnp.argmax(vals)
    return shortlist[best], vals[best]


def maximise_ucb_batch(keys, posts, kappa=3.0, cfg: MaximiserConfig = MaximiserConfig()):
    """vmap of maximise_ucb over bodies: keys [B], posts with leading batch axis."""
    return jax.vmap(lambda k, p: maximise_ucb(k, p, kappa, cfg))(keys, posts)
