import jax
import numpy as np
import pytest

from mjxevo.learn import latin_hypercube


@pytest.mark.parametrize("n,d", [(1, 4), (3, 40), (5, 7), (50, 3), (1000, 2)])
def test_each_column_has_one_point_per_stratum(n, d):
    pts = np.asarray(jax.jit(latin_hypercube, static_argnums=(1, 2))(jax.random.key(n), n, d))
    assert pts.shape == (n, d)
    assert np.all(pts >= 0.0) and np.all(pts < 1.0)
    strata = np.floor(pts * n).astype(int)
    for col in strata.T:
        assert sorted(col.tolist()) == list(range(n))


def test_different_keys_give_different_designs_and_columns_are_not_identical():
    a = np.asarray(latin_hypercube(jax.random.key(0), 10, 4))
    b = np.asarray(latin_hypercube(jax.random.key(1), 10, 4))
    assert not np.allclose(a, b)
    ranks = np.argsort(a, axis=0)
    assert not all(np.array_equal(ranks[:, 0], ranks[:, j]) for j in range(1, 4))
