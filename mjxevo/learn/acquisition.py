"""Upper confidence bound acquisition and its batched maximiser.

The authors maximised UCB with 10,000 uniform random points + 10 L-BFGS-B restarts, then
10,000 N(0, 0.001) perturbations of the best point found.  Ours, per body (vmap over bodies):

1. screening: ``n_random`` uniform points, scored in chunks of ``candidate_chunk`` with the
   matmul distance form (bounded memory: batch x chunk x N_max floats), keeping the top
   ``n_refine_starts``;
2. refinement: ``refine_steps`` of projected, normalised gradient ascent (jax.grad of UCB,
   exact distances) from each of those starts with an adaptive per-start step (starts at
   ``refine_lr``, x1.5 on success, x0.5 on rejection, floor ``refine_lr * refine_lr_decay``);
   only improving steps are taken, so refinement never makes a start worse (stands in for
   the L-BFGS-B restarts);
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
    n_refine_starts: int = 10  # gradient ascent from the best screened points ...
    n_random_starts: int = 10  # ... and from fresh uniform points (diversity, like L-BFGS-B restarts)
    refine_steps: int = 50
    refine_lr: float = 0.05
    refine_lr_decay: float = 1e-3  # smallest step = refine_lr * refine_lr_decay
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
    """Projected, normalised gradient ascent with a per-start adaptive step (stands in for
    L-BFGS-B): a step is taken only if it raises UCB (then the step grows x1.5), otherwise
    it is rejected and the step halves.  Gradient components pushing out of the box at an
    active bound are dropped before normalising, so steps slide along the faces.  Monotone
    by construction: a start never ends worse than it began."""
    mask = post.dim_mask.astype(starts.dtype)

    def ucb_single(x):
        return ucb(post, x[None, :], kappa, exact=True)[0]

    value_and_grad = jax.vmap(jax.value_and_grad(ucb_single))

    def clean(g, x):
        g = jnp.where(jnp.isfinite(g), g, 0.0) * mask
        outward = ((x <= 0.0) & (g < 0.0)) | ((x >= 1.0) & (g > 0.0))
        return jnp.where(outward, 0.0, g)

    v0, g0 = value_and_grad(starts)
    v0 = jnp.where(jnp.isfinite(v0), v0, -jnp.inf)
    lr0 = jnp.full((starts.shape[0],), cfg.refine_lr, starts.dtype)
    min_lr = cfg.refine_lr * cfg.refine_lr_decay

    def body(carry, _):
        x, v, g, lr = carry
        g = clean(g, x)
        direction = g / (jnp.linalg.norm(g, axis=-1, keepdims=True) + 1e-30)
        x_new = jnp.clip(x + lr[:, None] * direction, 0.0, 1.0) * mask
        v_new, g_new = value_and_grad(x_new)
        accept = jnp.isfinite(v_new) & (v_new > v)
        x = jnp.where(accept[:, None], x_new, x)
        v = jnp.where(accept, v_new, v)
        g = jnp.where(accept[:, None], g_new, g)
        lr = jnp.maximum(jnp.where(accept, lr * 1.5, lr * 0.5), min_lr)
        return (x, v, g, lr), None

    (x, v, _, _), _ = jax.lax.scan(body, (starts, v0, g0, lr0), None, length=cfg.refine_steps)
    return x, v


def maximise_ucb(key: jax.Array, post: gp_lib.GPPosterior, kappa: float = 3.0,
                 cfg: MaximiserConfig = MaximiserConfig()):
    """Maximise UCB for ONE body.  Returns (x_best [D_max], ucb_best [])."""
    dim = post.X.shape[-1]
    dtype = post.X.dtype
    mask = post.dim_mask.astype(dtype)
    random_key, start_key, perturb_key = jax.random.split(key, 3)

    def uniform_chunk(k, n):
        return jax.random.uniform(k, (n, dim), dtype) * mask

    n_starts = max(1, cfg.n_refine_starts)
    starts, _ = _score_chunks(post, uniform_chunk, max(cfg.n_random, n_starts),
                              cfg.candidate_chunk, n_starts, kappa,
                              jnp.full((dim,), 0.5, dtype), random_key, dim)
    if cfg.n_random_starts > 0:
        fresh = uniform_chunk(start_key, cfg.n_random_starts)
        starts = jnp.concatenate([starts, fresh])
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
