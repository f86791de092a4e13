"""Learning many bodies in chunks (mjxevo.lifetime) against a template-growing backend."""

import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, LearnConfig, PHYSICS_PRESETS, TerrainConfig
from mjxevo.lifetime import body_key, body_keys, learn_bodies
from mjxevo.sim.backends.mjx_backend import MjxSimulator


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


STEPS = {1: 1, 3: 3, 5: 5, 30: 28, 50: 46}  # budget: sequential steps of a generation (LHS rows: 0, 1, 1, 3, 5)


@pytest.mark.parametrize("budget,lamarckian", [(1, False), (3, False), (5, False), (30, False), (30, True), (50, False)])
def test_the_lhs_rows_are_one_step_told_in_their_order(monkeypatch, budget, lamarckian):
    """A chunk's learning (`chunk_learning`, driven by `learn_bodies` on a host backend):
    the first step asks for every body's Latin-hypercube rows at once (rows x bodies
    vectors, row j = every body's j-th design row, padding rows never asked), then one
    vector per body per step: B=30 takes 28 steps, B=50 46, B=1 1, B=3 3, B=5 5 (one LHS
    row: nothing changes), as `learning_steps` and `StreamRun.remaining_steps` count.  The
    GP is then told the rows one by one in their order, each with its own fitness, and a
    non-finite result counts once per vector.  The UCB proposals are replaced by a cheap
    stand-in (a function of the state; the real ones: tests/run/test_cli.py).

    Catches: the LHS rows still one per step (30 steps), the LHS step followed by a full
    budget of BO steps (31), rows laid out body-major where the results are read row-major
    (or the reverse: fitness told to the wrong row or body), rows told in another order,
    padding rows evaluated, non-finite counted once per step instead of per vector, the
    inherited first row (Lamarckian) lost, and a step count that still counts evaluations."""
    from types import SimpleNamespace

    import jax.numpy as jnp

    from mjxevo import lifetime
    from mjxevo.learn import bo
    from mjxevo.stream import StreamRun

    def stand_in(state, config):  # what propose does in the design phase, a state hash after it
        if config.budget > 1 and int(state.count[0]) < config.n_init:
            return bo._propose_design(state)
        h = jnp.sin(state.X.sum(axis=(1, 2))[:, None] * 7.1 + state.y.sum(axis=1)[:, None] + jnp.arange(state.X.shape[2]))
        return (0.5 + 0.5 * h) * state.dim_mask

    tells = []
    real_tell = bo.tell_jit
    monkeypatch.setattr(bo, "propose_jit", stand_in)
    monkeypatch.setattr(bo, "tell_jit", lambda state, x, f: (tells.append((state, np.asarray(x), np.asarray(f))), real_tell(state, x, f))[1])

    class Host:  # fitness a function of the vector; non-finite where its first gene is above 0.5 (several LHS rows a body)
        batch_size = 3
        requests = []

        def prepare(self, bodies, context=()):
            return bodies

        def evaluate(self, handle, learned):
            return self.evaluate_many([(handle, learned)])[0]

        def evaluate_many(self, requests):
            self.requests.append([len(x) for _, x in requests])
            return [(np.where(x[:, 0] > 0.5, np.nan, np.sin(9 * x).sum(axis=1)), x[:, 0] > 0.5) for _, x in requests]

    rng = np.random.default_rng(5)
    bodies = [random_body(rng, int(rng.integers(5, 11)), 3) for _ in range(2)]  # a chunk of 3: one padding row
    cfg = LearnConfig(budget=budget, lamarckian=lamarckian)
    host = Host()
    out = learn_bodies(host, bodies, body_keys(1, 2, 2), cfg)
    rows = max(1, budget // 10) if budget > 1 else 1
    assert len(host.requests) == STEPS[budget] == lifetime.learning_steps(cfg)
    assert host.requests[0] == [2] * rows and all(r == [2] for r in host.requests[1:])
    run = StreamRun(SimpleNamespace(cfg=SimpleNamespace(generations=4, learn=cfg), next_generation=0), None)
    assert run.remaining_steps() == 5 * STEPS[budget]
    if budget == 1:
        return
    design = np.asarray(tells[0][0].initial_design)
    assert len(tells) == budget
    for j, (_, x, f) in enumerate(tells[:rows]):  # the LHS rows, told one by one in their order
        np.testing.assert_array_equal(x, design[:, j])
        np.testing.assert_array_equal(f[:2], np.where(x[:2, 0] > 0.5, np.nan, np.sin(9 * x[:2].astype(np.float32)).sum(axis=1)))
        assert f[2] == 0.0  # padding: never evaluated
    for i, o in enumerate(out):
        d = bodies[i].learn_dimension(lifetime.GENES_PER_SET)
        np.testing.assert_array_equal(o.samples_x[:rows], design[i, :rows, :d])
        if lamarckian:
            np.testing.assert_allclose(o.samples_x[0], lifetime._inherited(bodies[i])[:d], atol=1e-6)
        assert o.nonfinite == int((o.samples_x[:, 0] > 0.5).sum())


def test_stacked_learner_steps_give_each_chunk_the_numbers_it_gets_alone(monkeypatch):
    """Learner steps in stacks (an accelerator's path, forced here on the CPU): three chunks
    learning side by side, each step of all three computed by `learn_together` in ONE stacked
    call, give every chunk the samples and outcome it gets driven alone (in stacks of its own,
    padded with copies of itself), bit for bit; the stream's step then costs one call where it
    cost one per chunk.  Catches: a stack handing one chunk's state or proposal to another
    (shifted, reversed), padding rows leaking into a chunk, a step still computed chunk by
    chunk, and the last tell lost (the last sample row left empty).  The stacked step is compiled
    by `warm_stacked` in a thread when the first chunk starts, for exactly the shapes the steps
    then use: catches no warm-up (the first BO step of a study waiting 13-16 s for the compile on
    an H100) and a warm-up of other shapes or types (a second compile)."""
    from mjxevo import lifetime

    monkeypatch.setattr(lifetime, "stacked_learners", lambda: True)
    monkeypatch.setattr(lifetime, "_warming", {})
    lifetime._tell_propose_stacked.clear_cache()
    calls = []
    run_stacked = lifetime._run_stacked
    monkeypatch.setattr(lifetime, "_run_stacked", lambda steps: (calls.append(len(steps)), run_stacked(steps))[1])
    cfg = LearnConfig(budget=5, n_random=64, n_perturb=64)
    rng = np.random.default_rng(11)
    chunks = [[random_body(rng, int(rng.integers(5, 9)), 4) for _ in range(2)] for _ in range(3)]
    keys = [body_keys(3, 1, 6)[2 * j : 2 * j + 2] for j in range(3)]

    def fitness(x):  # of a chunk's vectors, [n, D_MAX] -> [n]
        return np.sin(9 * x).sum(axis=1), np.zeros(len(x), bool)

    first = lifetime.chunk_learning(chunks[0], keys[0], cfg, 3)
    next(first)
    (warming,) = lifetime._warming.values()
    warming.join()
    assert lifetime._tell_propose_stacked._cache_size() == 1
    alone = [lifetime.drive(lifetime.chunk_learning(b, k, cfg, 3), lambda p: fitness(p.vectors())) for b, k in zip(chunks, keys)]
    steps_alone = list(calls)
    calls.clear()
    learnings = [lifetime.chunk_learning(b, k, cfg, 3) for b, k in zip(chunks, keys)]
    proposals = [next(g) for g in learnings]
    together = [None] * 3
    while any(t is None for t in together):
        results = [fitness(p.vectors()) for p in proposals]
        for j, g in enumerate(learnings):
            try:
                proposals[j] = g.send(results[j])
            except StopIteration as done:
                together[j], proposals[j] = done.value, None
        lifetime.learn_together(proposals)
    # budget 5 (one design row, proposed as the first step): the first proposal alone, then 4 tell +
    # propose steps, the last tell alone
    assert steps_alone == [1] * 12 and calls == [3] * 4
    for a, t in zip(alone, together):
        for oa, ot in zip(a, t):
            assert oa.fitness == ot.fitness and len(ot.samples_y) == 5 and np.any(ot.samples_x[-1] != 0)  # the 5th told
            np.testing.assert_array_equal(oa.samples_x, ot.samples_x)
            np.testing.assert_array_equal(oa.params, ot.params)
    assert not np.array_equal(together[0][0].samples_x, together[1][0].samples_x)  # premise: the chunks differ
    assert lifetime._tell_propose_stacked._cache_size() == 1  # the warm-up's compile served every stacked step
