import jax
import jax.numpy as jnp
import numpy as np

from mjxevo import learn


def test_mutation_stays_in_unit_box_with_right_noise_scale():
    genes = jnp.full((20_000, 10), 0.5)
    mutated = np.asarray(learn.mutate_genes(jax.random.key(0), genes))
    assert np.all((mutated >= 0) & (mutated <= 1))
    noise = mutated - 0.5  # clipping is ~never active 5 sigma from the bounds
    assert abs(noise.mean()) < 0.002
    assert abs(noise.std() - 0.1) < 0.002
    assert learn.EVOSEARCH_SIGMA == 0.1


def test_mutation_clips_at_the_bounds_and_respects_dim_mask():
    genes = jnp.concatenate([jnp.zeros((5000, 3)), jnp.ones((5000, 3))], 1)
    mask = jnp.arange(6) < 5
    mutated = np.asarray(learn.mutate_genes(jax.random.key(1), genes, 0.3, dim_mask=mask))
    assert np.all((mutated >= 0) & (mutated <= 1))
    # about half of the draws hit each bound and are clipped onto it
    assert 0.4 < np.mean(mutated[:, :3] == 0.0) < 0.6
    assert 0.4 < np.mean(mutated[:, 3:5] == 1.0) < 0.6
    assert np.all(mutated[:, 5] == 0)


def test_evosearch_evaluate_and_lamarckian_write_back():
    genes = learn.random_genes(jax.random.key(2), learn.dim_mask_for([3, 5], 5))
    res = learn.evosearch_evaluate(lambda x: -jnp.sum(x, -1), genes)
    np.testing.assert_allclose(res.best_fitness, -np.asarray(genes).sum(-1), rtol=1e-6)
    assert res.X.shape == (2, 1, 5) and np.all(np.asarray(res.count) == 1)
    learned = res.__class__(best_fitness=res.best_fitness, best_params=genes * 0 + 0.25,
                            X=res.X, y=res.y, count=res.count)
    np.testing.assert_array_equal(learn.lamarckian_genes(genes, learned), genes)
    np.testing.assert_array_equal(learn.lamarckian_genes(genes, learned, enabled=True),
                                  learned.best_params)
