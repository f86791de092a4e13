"""Small dense factorisations in plain jnp ops, and a switch that makes MJX use them.

Why: on the CPU, jaxlib 0.10 lowers a vmapped batch of Cholesky factorisations to LAPACK
calls spread over XLA's intra-op thread pool, and on a 2-thread pool two of them can wait
on each other's sub-tasks forever (docs/design.md, "Known issue").  The GP and MJX's own
solver (`jax.scipy.linalg.cho_factor` / `cho_solve` for the mass matrix, the implicit
integrator and the Newton Hessian) are the callers.  The matrices are tiny (n <= ~50), so
a column loop costs little on any device; on a GPU cuSOLVER is fine and stays in use.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
import jax.scipy.linalg


def cholesky_lower(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of one SPD matrix [n, n] (NaN/inf when not SPD).

    Left-looking, one column per loop step; reads only the lower triangle of ``a``.
    """
    n = a.shape[-1]
    rows = jnp.arange(n)

    def column(j, L):
        lj = L[j]  # row j: columns < j are final, the rest still 0
        diag = jnp.sqrt(a[j, j] - jnp.dot(lj, lj))
        below = (a[:, j] - L @ lj) / diag
        return L.at[:, j].set(jnp.where(rows > j, below, jnp.where(rows == j, diag, 0.0)))

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


def solve_lower(L: jax.Array, b: jax.Array, transpose: bool = False) -> jax.Array:
    """x with L x = b (or L^T x = b), L [n, n] lower triangular; b [n] or [n, k].

    Only the lower triangle of ``L`` is read.
    """
    n = L.shape[-1]
    L = jnp.tril(L)
    A = L.T if transpose else L  # upper triangular when transposed: solve backwards
    vector = b.ndim == 1
    rhs = b[:, None] if vector else b
    x = jnp.zeros_like(rhs)

    def row(step, x):
        i = n - 1 - step if transpose else step
        xi = (rhs[i] - A[i] @ x) / A[i, i]  # unsolved entries of x are still 0
        return x.at[i].set(xi)

    x = jax.lax.fori_loop(0, n, row, x)
    return x[:, 0] if vector else x


def cho_factor(a, lower: bool = False, overwrite_a: bool = False, check_finite: bool = True):
    """Drop-in for `jax.scipy.linalg.cho_factor` (the unused triangle is zero)."""
    del overwrite_a, check_finite
    L = cholesky_lower(a)
    return (L if lower else L.T), lower


def cho_solve(c_and_lower, b, overwrite_b: bool = False, check_finite: bool = True):
    """Drop-in for `jax.scipy.linalg.cho_solve`; reads only the factor's own triangle."""
    del overwrite_b, check_finite
    c, lower = c_and_lower
    L = c if lower else jnp.swapaxes(c, -1, -2)
    return solve_lower(L, solve_lower(L, b), transpose=True)


@contextlib.contextmanager
def plain_cholesky_in_jax_scipy(enabled: bool = True):
    """While tracing inside this block, `jax.scipy.linalg.cho_factor`/`cho_solve` are the
    plain-jnp versions above (MJX looks them up at trace time).  Restored on exit."""
    if not enabled:
        yield
        return
    module = jax.scipy.linalg
    saved = module.cho_factor, module.cho_solve
    module.cho_factor, module.cho_solve = cho_factor, cho_solve
    try:
        yield
    finally:
        module.cho_factor, module.cho_solve = saved
