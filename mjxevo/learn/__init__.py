"""Lifetime learning of robot controllers: batched Bayesian optimisation (SPEC section 4).

Design: every body's learning data lives in FIXED-SIZE MASKED buffers -- observations
[N_max = budget] with a count, and inputs [D_max] with a per-body ``dim_mask`` -- so bodies
with different numbers of parameter sets (dimension 5..40) and different progress share one
vmapped, jitted computation: one compile serves every body of every generation.  Padding
dimensions are masked out of kernel distances and padding observations get identity
kernel rows, so padding never changes a posterior.  All functions are pure JAX over
explicit state (frozen dataclass pytrees) and explicit PRNG keys.

Modules: ``gp`` (Matern-5/2 GP), ``lhs`` (Latin hypercube), ``acquisition`` (UCB and its
maximiser), ``bo`` (the learning loop), ``evosearch`` (no-learning mutation + Lamarckian
write-back).
"""

from mjxevo.learn.acquisition import MaximiserConfig, maximise_ucb, maximise_ucb_batch, ucb
from mjxevo.learn.bo import (
    BOConfig,
    BOState,
    LearnResult,
    dim_mask_for,
    init,
    init_from_keys,
    learn,
    learn_fused,
    posteriors,
    propose,
    propose_jit,
    result,
    tell,
    tell_jit,
)
from mjxevo.learn.evosearch import (
    EVOSEARCH_SIGMA,
    evosearch_evaluate,
    lamarckian_genes,
    mutate_genes,
    random_genes,
)
from mjxevo.learn.gp import GPPosterior, fit, matern52, predict, predict_standardised
from mjxevo.learn.lhs import latin_hypercube

__all__ = [
    "BOConfig", "BOState", "LearnResult", "MaximiserConfig", "GPPosterior",
    "init", "init_from_keys", "propose", "propose_jit", "tell", "tell_jit", "result",
    "learn", "learn_fused", "dim_mask_for", "posteriors",
    "fit", "predict", "predict_standardised", "matern52",
    "ucb", "maximise_ucb", "maximise_ucb_batch", "latin_hypercube",
    "mutate_genes", "random_genes", "evosearch_evaluate", "lamarckian_genes", "EVOSEARCH_SIGMA",
]
