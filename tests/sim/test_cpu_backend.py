"""MuJoCo C backend: determinism, non-finite handling, parallel pool equals serial, torque limit."""

import mujoco
import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.backends.cpu import CpuJob, CpuPool, rollout, score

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
    """Determinism, and the robot moving under its controller, measured from where it has
    landed (t = 1 s: it spawns 0.1 m up, falls and settles), not from the spawn point, whose
    fall alone would pass.  Null: the same body with zero amplitude (the servos hold 0) stays
    within 5 mm over the same 2 s (measured 0.005 m; driven: 0.115 m)."""
    job = _job(2)
    control = ControlConfig(duration=3.0)
    a = rollout(job, control, FIT, JR, record=True)
    b = rollout(job, control, FIT, JR, record=True)
    assert a.fitness == b.fitness and np.array_equal(a.trajectory, b.trajectory)
    assert not a.nonfinite
    landed = 20  # ticks of 0.05 s
    moved = lambda traj: np.abs(traj[landed:, :2] - traj[landed, :2]).max()  # noqa: E731
    still = rollout(CpuJob(job.xml, job.genes * np.array([0, 1, 1, 1, 1]), job.neighbours), control, FIT, JR, record=True)
    assert moved(a.trajectory) > 0.05 and moved(still.trajectory) < 0.01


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
    from mjxevo.sim.backends import cpu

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


def _one_hinge_model():
    from mjxevo.body.genotype import CORE, HINGE, Body, Module

    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=0)
    xml = body_to_mjcf(Body(core), BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["reference"])
    return mujoco.MjModel.from_xml_string(xml)


def saturated_joint_torque(m, d, forward) -> tuple[float, float]:
    """Drive the hinge as hard as a controller can: the largest target (the joint range) while
    the joint moves away from it at about the servo's top speed.  Returns (the joint's total
    actuator torque, what the two actuators ask for before any limit)."""
    d.qvel[6] = -6.0
    d.ctrl[0] = 1.047197551  # SPEC 1 joint range: the largest target
    d = forward(m, d)
    asked = 5.0 * 1.047197551 + 0.05 * 6.0  # kp * error + kv * speed (SPEC 1)
    return float(np.asarray(d.qfrc_actuator)[6]), asked


def test_torque_limit_bounds_the_joints_total_actuator_torque():
    """SPEC 1: 0.948013269 N m bounds the sum of the position and velocity servos on the joint.
    The state asks 5.536 N m; a limit on each actuator separately would let 0.948 + 0.3 through
    (the velocity servo's 0.05 * 6 adds to the saturated position servo), no limit 5.536."""
    m = _one_hinge_model()

    def forward(m, d):
        mujoco.mj_forward(m, d)
        return d

    total, asked = saturated_joint_torque(m, mujoco.MjData(m), forward)
    assert asked > 5 and total == pytest.approx(0.948013269, abs=1e-9)
