"""Learning many bodies in chunks (mjxevo.lifetime) against a template-growing backend."""

import numpy as np

from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, LearnConfig, PHYSICS_PRESETS, TerrainConfig
from mjxevo.lifetime import body_key, body_keys, learn_bodies
from mjxevo.sim.mjx_backend import MjxSimulator


class TemplateOnlyBackend:
    """Grows a real MJX template exactly as MjxBackend.prepare does, but scores on the host
    (fitness = sum of the controller genes), so no rollout is compiled."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size
        self.sim = MjxSimulator(BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["fast"], ControlConfig(), FitnessConfig(), batch_size)
        self.not_hosted = 0

    def prepare(self, bodies, context=()):
        self.not_hosted += len(self.sim.fit(bodies, list(context)))
        return len(bodies)

    def evaluate(self, handle, learned):
        return learned.sum(axis=1)[:handle].astype(float), np.zeros(handle, bool)


def test_a_first_generation_in_many_chunks_grows_the_template_once():
    rng = np.random.default_rng(3)
    bodies = [random_body(rng, int(rng.integers(5, 11)), 4) for _ in range(40)]
    backend = TemplateOnlyBackend(batch_size=10)
    keys = body_keys(0, 0, len(bodies))
    outcomes = learn_bodies(backend, bodies, keys, LearnConfig(budget=1))
    assert len(outcomes) == len(bodies) and backend.not_hosted == 0
    assert all(backend.sim.fits(b) for b in bodies)
    assert backend.sim.template_growths == 1
    # The chunks' own bodies alone would have grown it chunk after chunk.
    alone = TemplateOnlyBackend(batch_size=10)
    for start in range(0, len(bodies), 10):
        alone.prepare(bodies[start : start + 10])
    assert alone.sim.template_growths > 1


def test_batched_body_keys_equal_one_by_one():
    for seed, generation in [(0, 0), (7, 123), (2**31 - 1, 9994)]:
        batch = body_keys(seed, generation, 60)
        assert batch.shape == (60, 2)
        np.testing.assert_array_equal(batch, np.stack([body_key(seed, generation, i) for i in range(60)]))
