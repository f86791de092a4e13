"""Learners next to BO (SPEC section 8).

* ``evosearch``: no lifetime learning.  A body's controller genes (in [0, 1]^(5k)) are
  inherited from its parent and mutated with N(0, sigma=0.1) noise clipped to [0, 1]; the
  body is evaluated once with those genes (``evosearch_evaluate``).
* Lamarckian inheritance (off by default): after learning, the best learned parameters are
  written back into the genotype so children inherit them (``lamarckian_genes``).  The
  caller owns the genotype; these helpers only return arrays.

Padding dimensions (``dim_mask`` False) are kept at 0 so that masked buffers stay clean.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from mjxevo.learn.bo import LearnResult

EVOSEARCH_SIGMA = 0.1


def random_genes(key: jax.Array, dim_mask: jax.Array) -> jax.Array:
    """Fresh uniform genes [..., D_max] (e.g. for the initial population)."""
    dim_mask = jnp.asarray(dim_mask, bool)
    return jax.random.uniform(key, dim_mask.shape) * dim_mask


def mutate_genes(key: jax.Array, genes: jax.Array, sigma: float = EVOSEARCH_SIGMA,
                 dim_mask: Optional[jax.Array] = None) -> jax.Array:
    """genes + N(0, sigma^2) noise, clipped to [0, 1]; any shape.  Padding dims -> 0."""
    genes = jnp.asarray(genes)
    mutated = jnp.clip(genes + sigma * jax.random.normal(key, genes.shape, genes.dtype), 0.0, 1.0)
    if dim_mask is not None:
        mutated = mutated * jnp.asarray(dim_mask, bool)
    return mutated


def evosearch_evaluate(objective: Callable, genes: jax.Array) -> LearnResult:
    """Budget-1 'learning' with inherited genes: one evaluation, returned in the same
    LearnResult layout as BO (X [batch, 1, D], y [batch, 1])."""
    fitness = jnp.asarray(objective(genes))
    finite = jnp.isfinite(fitness)
    return LearnResult(
        best_fitness=jnp.where(finite, fitness, -jnp.inf),
        best_params=genes,
        X=genes[:, None, :],
        y=jnp.where(finite, fitness, 0.0)[:, None],
        count=jnp.ones(fitness.shape, jnp.int32),
    )


def lamarckian_genes(inherited_genes: jax.Array, learned: LearnResult,
                     enabled: bool = False) -> jax.Array:
    """Genes to store in the genotype after learning: the learned best parameters when
    Lamarckian inheritance is ``enabled``, else the inherited genes unchanged."""
    return jnp.where(enabled, learned.best_params, inherited_genes)
