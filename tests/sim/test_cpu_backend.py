"""MuJoCo C backend: determinism, non-finite handling, parallel pool equals serial."""

import numpy as np

from mjxevo.body import random_body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.cpu import CpuJob, CpuPool, rollout, score

CONTROL = ControlConfig(duration=1.0)
FIT = FitnessConfig()
JR = BodyConfig().geometry.joint_range


def _job(seed, env="flat", genes=None):
    rng = np.random.default_rng(seed)
    body = random_body(rng, 8, 2)
    xml = body_to_mjcf(body, BodyConfig(), TerrainConfig(env), PHYSICS_PRESETS["fast"])
    g = hinge_genes(body, rng.random(10) if genes is None else genes)
    return CpuJob(xml, g, body.neighbour_matrix())


def test_rollout_is_deterministic_and_moves():
    job = _job(1)
    a = rollout(job, CONTROL, FIT, JR, record=True)
    b = rollout(job, CONTROL, FIT, JR, record=True)
    assert a.fitness == b.fitness and np.array_equal(a.trajectory, b.trajectory)
    assert not a.nonfinite
    assert np.abs(a.trajectory[-1] - a.trajectory[0]).max() > 1e-3


def test_nonfinite_controller_gives_zero_and_flag():
    job = _job(2, genes=np.full(10, np.nan))
    r = rollout(job, CONTROL, FIT, JR)
    assert r.nonfinite and r.fitness == 0.0


def test_score_rules():
    assert score(0.0, np.array([1.0, 0, 0.1]), False, FIT) == (1.0, False)
    assert score(0.0, np.array([1.0, 0, -2.0]), False, FIT) == (0.0, True)
    assert score(0.0, np.array([np.nan, 0, 0]), True, FIT)[0] == 0.0


def test_pool_equals_serial():
    jobs = [_job(s, env) for s in range(3) for env in ("flat", "hills")]
    serial = [rollout(j, CONTROL, FIT, JR).fitness for j in jobs]
    with CpuPool(CONTROL, FIT, JR, workers=2) as pool:
        fit, bad = pool.map(jobs)
    assert np.array_equal(fit, serial) and not bad.any()


def test_model_cache_is_bounded_and_keeps_the_recently_used(monkeypatch):
    """Catches a cache that grows without bound, or one cleared when full: a stream step
    holds more bodies than a lockstep group (900 in the paper's study), and every worker
    sees all of them, so a cleared cache recompiles every model every step."""
    from mjxevo.sim import cpu

    monkeypatch.setattr(cpu, "MODEL_CACHE_SIZE", 3)
    monkeypatch.setattr(cpu, "_MODEL_CACHE", type(cpu._MODEL_CACHE)())
    a, b, c, d = (_job(s).xml for s in (11, 12, 13, 14))
    first = cpu.compiled_model(a)
    cpu.compiled_model(b)
    cpu.compiled_model(c)
    assert cpu.compiled_model(a) is first  # a hit moves it to the recent end
    cpu.compiled_model(d)  # evicts b, the least recently used
    assert len(cpu._MODEL_CACHE) == 3
    assert cpu.compiled_model(a) is first
    assert cpu.compiled_model(b) is not None and len(cpu._MODEL_CACHE) == 3
