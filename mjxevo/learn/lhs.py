"""Latin hypercube sampling (jittable, explicit key).

Each column is an independent random permutation of the n strata [i/n, (i+1)/n) plus a
uniform offset inside the stratum, so every column has exactly one point per stratum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def latin_hypercube(key: jax.Array, n: int, dim: int, dtype=None) -> jax.Array:
    """n points in [0, 1)^dim, one per stratum in every column.  ``n`` and ``dim`` static."""
    dtype = dtype or jnp.zeros(()).dtype  # float32, or float64 when x64 is enabled
    perm_key, offset_key = jax.random.split(key)
    column_keys = jax.random.split(perm_key, dim)
    # strata[i, d] = stratum index of point i in column d
    strata = jax.vmap(lambda k: jax.random.permutation(k, n), out_axes=1)(column_keys)
    offsets = jax.random.uniform(offset_key, (n, dim), dtype)
    points = (strata.astype(dtype) + offsets) / n
    # Rounding of (i + u) / n could land exactly on the upper edge; keep it in its stratum.
    upper = (strata.astype(dtype) + 1.0) / n
    return jnp.minimum(points, jnp.nextafter(upper, jnp.zeros_like(upper)))
