"""Backends for one stream: evaluate_many == evaluate per handle, one MJX template (one
compile) for flat and hilly worlds and every controller count, and which runs share."""

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset
from mjxevo.run.backends import shared_backends
from mjxevo.sim import MjxBackend, MujocoBackend, SimSettings, bucket_sizes

FLAT = TerrainConfig("flat")
HILLS = TerrainConfig("hills", first_ridge=0.3)  # a ridge under the spawn: the terrain matters at once
SETTINGS = SimSettings(BodyConfig(), HILLS, physics_preset("fast"), ControlConfig(duration=0.5), FitnessConfig())


def _requests(seed=5):
    """Two handles' worth of bodies: flat with 1 parameter set, hills with 4."""
    rng = np.random.default_rng(seed)
    flat = [random_body(rng, int(rng.integers(5, 9)), 1) for _ in range(2)]
    hills = [random_body(rng, int(rng.integers(5, 9)), 4) for _ in range(2)]
    return flat, hills, rng.random((2, 40)).astype(np.float32), rng.random((2, 40)).astype(np.float32)


def test_mujoco_evaluate_many_equals_evaluate_per_handle():
    """Catches results handed back to the wrong request, or a handle simulated on the
    backend's default terrain instead of its own (flat and hills give other fitness)."""
    flat, hills, xf, xh = _requests()
    b = MujocoBackend(SETTINGS, batch_size=4, workers=1)
    hf, hh = b.prepare(flat, terrain=FLAT), b.prepare(hills, terrain=HILLS)
    many = b.evaluate_many([(hf, xf), (hh, xh)])
    for (f, bad), (g, bad1) in zip(many, [b.evaluate(hf, xf), b.evaluate(hh, xh)]):
        np.testing.assert_array_equal(f, g)
        np.testing.assert_array_equal(bad, bad1)
    on_hills = b.evaluate(b.prepare(flat, terrain=HILLS), xf)[0]
    assert not np.array_equal(on_hills, many[0][0])  # the terrain is the handle's


def test_mjx_fallback_bodies_equal_mujoco_c():
    """With no template budget every body goes to the MuJoCo C fallback: evaluate_many
    then equals MuJoCo C exactly (no rollout compiled).  Catches fallback rows scattered
    to the wrong bodies or simulated on the wrong terrain."""
    from mjxevo.sim.backends.mjx_backend import compile_count

    flat, hills, xf, xh = _requests(7)
    mjx = MjxBackend(SETTINGS, batch_size=4, max_templates=0, workers=1)
    c = MujocoBackend(SETTINGS, batch_size=4, workers=1)
    before = compile_count()
    got = mjx.evaluate_many([(mjx.prepare(flat, terrain=FLAT), xf), (mjx.prepare(hills, terrain=HILLS), xh)])
    want = c.evaluate_many([(c.prepare(flat, terrain=FLAT), xf), (c.prepare(hills, terrain=HILLS), xh)])
    for (f, bad), (g, bad1) in zip(got, want):
        np.testing.assert_array_equal(f, g)
        np.testing.assert_array_equal(bad, bad1)
    assert mjx.fallback_bodies == 4 and compile_count() == before


def test_mjx_one_template_for_both_terrains_and_controller_counts():
    """Flat (1 set) and hills (4 sets) bodies in one rollout: the same fitness as each
    handle alone, one compile for all of it, and the flat bodies walk as in a template
    without ridges (the parked ridge boxes are inert).

    Catches ridge boxes left in a flat world (the spawn stands on the first ridge), rows of
    one request given another's controller vectors, and batch shapes that recompile."""
    from mjxevo.sim.backends.mjx_backend import compile_count

    flat, hills, xf, xh = _requests()
    world = MjxBackend(SETTINGS, batch_size=4, workers=1, world=HILLS)
    context = flat + hills
    hf, hh = world.prepare(flat, context, terrain=FLAT), world.prepare(hills, context, terrain=HILLS)
    before = compile_count()
    many = world.evaluate_many([(hf, xf), (hh, xh)])  # 4 rows: the largest bucket, 4
    single = [world.evaluate(hf, xf), world.evaluate(hh, xh)]  # each padded to 4: the same shape
    assert compile_count() - before == 1
    for (f, bad), (g, _) in zip(many, single):
        assert not bad.any()
        np.testing.assert_allclose(f, g, atol=1e-6)
    plain = MjxBackend(dataclasses.replace(SETTINGS, terrain=FLAT), batch_size=4, workers=1)
    ref = plain.evaluate(plain.prepare(flat, context), xf)[0]
    assert plain.sim.template == world.sim.template  # the same robot template, only the world differs
    np.testing.assert_allclose(many[0][0], ref, atol=1e-5)
    assert np.abs(many[1][0]).max() > 0


def test_bucket_sizes_are_few_and_fit_the_devices():
    """Catches a bucket list that grows with every batch (unbounded compiles)."""
    assert bucket_sizes(900, 1) == (113, 225, 450, 900)
    assert bucket_sizes(904, 8) == (120, 232, 456, 904)  # multiples of 8 devices
    assert bucket_sizes(1, 1) == (1,)
    # a stream's generation 0 in one rollout, and the steps between it and the steady ones padded by < 42 %
    assert bucket_sizes(900, 1, largest=4500) == (113, 225, 450, 900, 1273, 1800, 2546, 3600, 4500)
    assert bucket_sizes(900, 8, largest=4500) == (120, 232, 456, 904, 1280, 1800, 2552, 3600, 4504)
    assert bucket_sizes(900, 1, largest=1000) == (113, 225, 450, 900, 1000)
    assert bucket_sizes(900, 1, largest=900) == bucket_sizes(900, 1)
    # MuJoCo Warp's (a size costs a capture, not a compile): paper.toml's first step, its LHS rows included
    assert bucket_sizes(900, 1, largest=13500, between=8) == (113, 225, 450, 900, 1273, 1800, 2546, 3600, 5092, 7200, 10183, 13500)
    # MJX's four (each size compiles): evenly apart in log from the steady width, no 900 -> 5,092 gap
    assert bucket_sizes(900, 1, largest=13500) == (113, 225, 450, 900, 1547, 2659, 4570, 7855, 13500)


class _Index(int):
    """A stand-in body: its index in the step."""

    def morphology_key(self):
        return (int(self),)


class _CountingSim:
    """A stand-in template simulator: rows are body indices, a rollout's fitness is the row
    (so results can be checked), and every launch is counted with its size."""

    concurrent_launches = False
    template_growths = 0
    overflowed_bodies = 0  # (what the Warp backend reports after a rollout)

    def __init__(self):
        self.launches = []

    def fit(self, bodies, context=(), keys=None):
        return []

    class Rows(np.ndarray):
        growth = 0  # written for the current template

    def host_batch(self, bodies, terrain=None, keys=None):
        return np.array([b for b in bodies], float).view(self.Rows)

    @staticmethod
    def host_rows(batch, start, stop):
        return batch[start:stop]

    def device_batch(self, parts, size):
        rows = np.concatenate(parts)
        return np.concatenate([rows, np.zeros(size - len(rows))])

    def launch(self, batch, x):
        self.launches.append(len(batch))
        return SimpleNamespace(rows=batch, seconds=0.0)

    def collect(self, job):
        return job.rows, np.zeros(len(job.rows), bool)


def test_a_generation_zero_step_is_one_rollout():
    """paper.toml's generation 0 opens with one step of every initial body's Latin-hypercube
    rows (90 runs x 50 bodies: B=1 1 row, B=30 3, B=50 5 = 13,500 rows, each handle of 10 once
    per row, as `lifetime` submits them), and the backend the stream builds for it launches it
    in ONE rollout, every row getting its own result back.  Catches the stream's backends sized
    for a steady step only (900 bodies a rollout: the H200's 1 min 25 s first step), sized for
    the initial bodies without their LHS rows (4,500: three rollouts of 13 s one after another,
    H200 2026-12-22), and rows handed back to the wrong chunk."""
    from mjxevo.stream import make_stream_backends
    from mjxevo.study_plan import load_study, plan_study

    root = Path(__file__).resolve().parents[2]
    configs = [dataclasses.replace(c, backend="warp") for g in plan_study(load_study(root / "experiments" / "paper.toml")) for c in g.runs]
    assert len(configs) == 90 and sum(c.evolve.population for c in configs) == 4500  # SPEC 7's study, 50 initial bodies a run
    rows_of = {1: 1, 30: 3, 50: 5}  # SPEC 4: B/10 Latin-hypercube rows (B = 1: one random sample)
    assert sum(c.evolve.population * rows_of[c.learn.budget] for c in configs) == 13500
    backends = make_stream_backends(configs, workers=1, quiet=True)
    distinct = list({id(b): b for b in backends}.values())
    assert len(distinct) == 1  # flat and hills in one template
    rollouts = 0
    for backend in distinct:
        runs = [c for c, b in zip(configs, backends) if b is backend]
        backend.sim = _CountingSim()
        requests, start = [], 0
        for cfg in runs:
            for _ in range(5):  # a run's 50 initial bodies in chunks of its 10 offspring, each chunk once per LHS row
                handle = backend.prepare([_Index(i) for i in range(start, start + 10)])
                requests += [(handle, np.zeros((10, 40), np.float32)) for _ in range(rows_of[cfg.learn.budget])]
                start += 10
        out = backend.submit(requests).result()
        assert backend.sim.launches == [13500]
        rollouts += len(backend.sim.launches)
        expected = np.concatenate([np.asarray(h.host, float) for h, _ in requests])
        np.testing.assert_array_equal(np.concatenate([f for f, _ in out]), expected)
        backend.close()
    assert rollouts == 1


def test_which_runs_share_a_backend(monkeypatch):
    import mjxevo.run.backends as sim

    """MuJoCo C: everything that differs only in terrain and controller count shares; MJX
    and MuJoCo Warp: flat joins box hills (parked ridges), a heightfield and other physics
    do not.  Catches flat runs left in a template of their own (two rollouts per step: on
    an H200 a study stepped in 10.3 s so against 5.6 s in one template, bench/RESULTS.md),
    or a heightfield world put into a box-hills template (different structure)."""
    base = SimSettings(BodyConfig(), FLAT, physics_preset("fast"), ControlConfig(), FitnessConfig())
    hills = dataclasses.replace(base, terrain=TerrainConfig("hills"))
    hfield = dataclasses.replace(base, terrain=TerrainConfig("hills", hill_geometry="hfield"))
    c4 = dataclasses.replace(base, control=ControlConfig(n_controllers=4))
    ref = dataclasses.replace(base, physics=physics_preset("reference"))
    runs = [base, hills, hfield, c4, hills, ref]
    for template_backend in ("mjx", "warp", "hybrid"):  # MuJoCo Warp and the hybrid share MJX's templates (and their world)
        mjx = shared_backends([template_backend] * 6, runs)
        assert [m for m, _, _ in mjx] == [[0, 1, 3, 4], [2], [5]]
        assert mjx[0][2] == TerrainConfig("hills") and mjx[0][1].terrain == TerrainConfig("hills")
        assert mjx[1][2] is None and mjx[2][2] is None
    # a backend listed in OWN_FLAT_TEMPLATE keeps its flat runs in a template of their own
    monkeypatch.setattr(sim, "OWN_FLAT_TEMPLATE", ("warp",))
    warp = shared_backends(["warp"] * 6, runs)
    assert [m for m, _, _ in warp] == [[0, 3], [1, 4], [2], [5]] and all(w is None for _, _, w in warp)
    assert warp[0][1].terrain == FLAT and warp[1][1].terrain == TerrainConfig("hills")
    c = shared_backends(["mujoco"] * 6, runs)
    assert [m for m, _, _ in c] == [[0, 1, 2, 3, 4], [5]] and all(w is None for _, _, w in c)
    only_flat = shared_backends(["mjx"] * 2, [base, c4])
    assert [m for m, _, _ in only_flat] == [[0, 1]] and only_flat[0][2] is None


def test_the_generic_evaluate_many_loops_over_evaluate():
    """A backend that implements only prepare/evaluate (the contract's minimum) serves a
    stream too.  Catches a default that mixes up the requests' order."""
    from mjxevo.sim import Backend

    class Sums(Backend):
        def prepare(self, bodies, context=(), terrain=None):
            return list(bodies)

        def evaluate(self, handle, learned):
            return learned.sum(axis=1), np.zeros(len(handle), bool)

    b = Sums()
    out = b.evaluate_many([(b.prepare([1, 2]), np.ones((2, 40))), (b.prepare([3]), np.full((1, 40), 2.0))])
    assert [f.tolist() for f, _ in out] == [[40.0, 40.0], [80.0]]
