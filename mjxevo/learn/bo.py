"""Batched Bayesian optimisation of controller parameters (SPEC section 4).

One ``BOState`` holds the learning runs of a whole batch of bodies in fixed-size buffers
(N_max = budget, D_max = the largest dimension in the batch, ``dim_mask`` marks each body's
real dimensions).  Everything is a pure function of explicit state and keys:

    state = init(key, dim_mask, config)
    for _ in range(config.budget):
        x = propose(state, config)        # [batch, D_max]; pure, state unchanged
        f = objective(x)                  # any simulator: [batch] fitness (maximised)
        state = tell(state, x, f)

Schedule per body (all bodies move in lockstep, one evaluation per step):
  * budget == 1: one uniform random sample, no GP;
  * otherwise the first ``n_init`` (default max(1, budget // 10)) proposals are the rows of
    a Latin hypercube design drawn per body at ``init`` (``state.initial_design``), handed
    out one per call; the remaining ``budget - n_init`` proposals maximise GP-UCB.
    They depend on nothing learned: a driver may evaluate them all at once and ``tell``
    them one by one in their order, which is what ``propose`` would have handed out
    (`mjxevo.lifetime.chunk_learning` does: one step for the LHS rows).

Randomness: body b's key ``state.key[b]`` is folded with its observation count, so
``propose`` needs no key argument and a body's run depends only on its own key and data
(a vmapped batch computes what running the bodies one by one computes, but not bit for
bit: float rounding depends on the batch shape, and UCB steps amplify it; callers that
need identical results keep the batch shape, see `mjxevo.lifetime.chunk_learning`).

Non-finite fitness: stored in ``y`` as the worst finite value observed so far for that body
(0.0 if it has none), so it never poisons the GP; it never becomes ``best_y``.  A body
whose every sample was non-finite has ``best_y = -inf`` and ``best_x`` = its first sample.

Calls to ``tell`` beyond ``budget`` observations are ignored (buffers are full).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mjxevo.config import initial_design_rows
from mjxevo.learn import gp as gp_lib
from mjxevo.learn.acquisition import MaximiserConfig, maximise_ucb
from mjxevo.learn.lhs import latin_hypercube


@dataclasses.dataclass(frozen=True)
class BOConfig:
    """Static (hashable) learning settings; pass as a static argument under jit."""

    budget: int = 30
    n_init: Optional[int] = None  # None -> max(1, budget // 10); ignored when budget == 1
    kappa: float = 3.0
    length_scale: float = 0.2
    jitter: float = 1e-6  # added to the standardised kernel diagonal (float32 needs it)
    maximiser: MaximiserConfig = MaximiserConfig()

    def __post_init__(self):
        if self.budget < 1:
            raise ValueError("budget must be >= 1")
        if self.n_init is None:
            object.__setattr__(self, "n_init", initial_design_rows(self.budget))
        if self.budget > 1 and not (1 <= self.n_init <= self.budget):
            raise ValueError("n_init must be in [1, budget]")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BOState:
    X: jax.Array  # [batch, N_max, D_max] every sample so far (rows >= count are padding)
    y: jax.Array  # [batch, N_max] their (sanitised) fitness
    count: jax.Array  # [batch] int32 observations so far
    dim_mask: jax.Array  # [batch, D_max] bool
    best_x: jax.Array  # [batch, D_max] best sample so far
    best_y: jax.Array  # [batch] its fitness (-inf before any finite sample)
    key: jax.Array  # [batch] (typed) or [batch, 2] (raw) per-body PRNG keys
    initial_design: jax.Array  # [batch, max(n_init, 1), D_max] LHS rows, padding dims = 0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LearnResult:
    best_fitness: jax.Array  # [batch]
    best_params: jax.Array  # [batch, D_max]
    X: jax.Array  # [batch, budget, D_max] every sample in evaluation order
    y: jax.Array  # [batch, budget] their sanitised fitness
    count: jax.Array  # [batch]


def _float_dtype():
    return jnp.zeros(()).dtype


def init_from_keys(keys: jax.Array, dim_mask: jax.Array, config: BOConfig) -> BOState:
    """Initial state from one PRNG key per body (keys [batch] typed or [batch, 2] raw)."""
    dim_mask = jnp.asarray(dim_mask, bool)
    batch, d_max = dim_mask.shape
    dtype = _float_dtype()
    n_design = max(config.n_init, 1)

    def one(key, mask):
        design_key, step_key = jax.random.split(key)
        design = latin_hypercube(design_key, n_design, d_max, dtype) * mask.astype(dtype)
        return design, step_key

    design, step_keys = jax.vmap(one)(keys, dim_mask)
    return BOState(
        X=jnp.zeros((batch, config.budget, d_max), dtype),
        y=jnp.zeros((batch, config.budget), dtype),
        count=jnp.zeros((batch,), jnp.int32),
        dim_mask=dim_mask,
        best_x=jnp.zeros((batch, d_max), dtype),
        best_y=jnp.full((batch,), -jnp.inf, dtype),
        key=step_keys,
        initial_design=design,
    )


def init(key: jax.Array, dim_mask: jax.Array, config: BOConfig) -> BOState:
    """Initial state; ``key`` is one PRNG key, split into one key per body."""
    batch = jnp.shape(dim_mask)[0]
    return init_from_keys(jax.random.split(key, batch), dim_mask, config)


def _posterior(state_X, state_y, count, dim_mask, config: BOConfig):
    obs_mask = jnp.arange(state_X.shape[0]) < count
    return gp_lib.fit(state_X, state_y, obs_mask, dim_mask, config.length_scale, config.jitter)


def _propose_random(state: BOState) -> jax.Array:
    def one(key, count, mask):
        k = jax.random.fold_in(key, count)
        return jax.random.uniform(k, mask.shape, state.X.dtype) * mask.astype(state.X.dtype)

    return jax.vmap(one)(state.key, state.count, state.dim_mask)


def _propose_design(state: BOState) -> jax.Array:
    n = state.initial_design.shape[1]
    idx = jnp.clip(state.count, 0, n - 1)
    return jnp.take_along_axis(state.initial_design, idx[:, None, None], axis=1)[:, 0]


def posteriors(state: BOState, config: BOConfig) -> gp_lib.GPPosterior:
    """Each body's GP posterior (a batched `GPPosterior`): what ``propose`` maximises UCB of.
    Body b's depends on its own rows of ``state`` alone."""
    return jax.vmap(lambda X, y, count, mask: _posterior(X, y, count, mask, config))(
        state.X, state.y, state.count, state.dim_mask)


def _propose_ucb(state: BOState, config: BOConfig) -> jax.Array:
    def one(key, count, post):
        x, _ = maximise_ucb(jax.random.fold_in(key, count), post, config.kappa, config.maximiser)
        return x

    return jax.vmap(one)(state.key, state.count, posteriors(state, config))


def propose(state: BOState, config: BOConfig) -> jax.Array:
    """Next candidate per body [batch, D_max]; pure (the state is not advanced)."""
    if config.budget == 1:
        return _propose_random(state)
    in_design = state.count < config.n_init

    def mixed(_):
        # Bodies still in their LHS phase take their design row, the others UCB.
        return jnp.where(in_design[:, None], _propose_design(state), _propose_ucb(state, config))

    # Bodies normally move in lockstep: skip the GP entirely while all are in the design
    # phase (a real branch outside vmap; under an outer vmap it degrades to a select).
    return jax.lax.cond(jnp.all(in_design), lambda _: _propose_design(state), mixed, None)


def _sanitise(fitness, y, count):
    """Replace non-finite fitness by the worst finite observation of the body (else 0)."""
    obs = jnp.arange(y.shape[0]) < count
    have = jnp.any(obs)
    worst = jnp.where(have, jnp.min(jnp.where(obs, y, jnp.inf)), 0.0)
    return jnp.where(jnp.isfinite(fitness), fitness, worst)


def tell(state: BOState, candidates: jax.Array, fitness: jax.Array) -> BOState:
    """Record one evaluation per body: candidates [batch, D_max], fitness [batch]."""
    dtype = state.X.dtype
    candidates = jnp.asarray(candidates, dtype) * state.dim_mask.astype(dtype)
    fitness = jnp.asarray(fitness, dtype)
    n_max = state.X.shape[1]

    def one(X, y, count, best_x, best_y, x_new, f_new):
        valid = count < n_max
        idx = jnp.minimum(count, n_max - 1)
        finite = jnp.isfinite(f_new)
        f_store = _sanitise(f_new, y, count)
        X = X.at[idx].set(jnp.where(valid, x_new, X[idx]))
        y = y.at[idx].set(jnp.where(valid, f_store, y[idx]))
        improved = valid & ((finite & (f_new > best_y)) | (count == 0))
        best_x = jnp.where(improved, x_new, best_x)
        best_y = jnp.where(improved, jnp.where(finite, f_new, -jnp.inf), best_y)
        return X, y, count + valid.astype(count.dtype), best_x, best_y

    X, y, count, best_x, best_y = jax.vmap(one)(
        state.X, state.y, state.count, state.best_x, state.best_y, candidates, fitness
    )
    return dataclasses.replace(state, X=X, y=y, count=count, best_x=best_x, best_y=best_y)


def result(state: BOState) -> LearnResult:
    return LearnResult(best_fitness=state.best_y, best_params=state.best_x, X=state.X,
                       y=state.y, count=state.count)


propose_jit = jax.jit(propose, static_argnums=1)
tell_jit = jax.jit(tell)
# Compiled once per (batch, budget): eager, its vmap was traced again for every chunk that
# starts learning (~16-20 ms of host work per chunk, bench/RESULTS.md); the same values.
init_from_keys_jit = jax.jit(init_from_keys, static_argnums=2)


@functools.partial(jax.jit, static_argnums=(0, 3))
def learn_fused(objective: Callable, key: jax.Array, dim_mask: jax.Array,
                config: BOConfig, keys: Optional[jax.Array] = None) -> LearnResult:
    """Whole learning run as one jitted fori_loop; ``objective`` must be a pure JAX
    function (hashable, e.g. a module-level function) [batch, D_max] -> [batch].
    Pass ``keys`` (one per body) instead of splitting ``key`` to fix each body's keys."""
    dim_mask = jnp.asarray(dim_mask, bool)
    state = init_from_keys(keys, dim_mask, config) if keys is not None else init(key, dim_mask, config)

    def body(_, s):
        x = propose(s, config)
        return tell(s, x, objective(x))

    return result(jax.lax.fori_loop(0, config.budget, body, state))


def learn(objective: Callable, key: jax.Array, dim_mask, config: BOConfig,
          keys: Optional[jax.Array] = None) -> LearnResult:
    """Host-driven loop: ``objective`` is any Python callable mapping a NumPy array
    [batch, D_max] to [batch] fitness (e.g. a MuJoCo C simulator).  propose/tell are jitted
    once per (batch, D_max, config).  Pass ``keys`` (one per body) instead of splitting
    ``key`` to control each body's randomness."""
    dim_mask = jnp.asarray(dim_mask, bool)
    state = init_from_keys(keys, dim_mask, config) if keys is not None else init(key, dim_mask, config)
    for _ in range(config.budget):
        x = propose_jit(state, config)
        f = np.asarray(objective(np.asarray(x)), dtype=np.float64)
        state = tell_jit(state, x, jnp.asarray(f, state.y.dtype))
    return result(state)


def dim_mask_for(dims, d_max: int) -> jax.Array:
    """Boolean [len(dims), d_max] mask with the first dims[b] dimensions of body b real."""
    dims = jnp.asarray(dims)
    return jnp.arange(d_max)[None, :] < dims[:, None]
