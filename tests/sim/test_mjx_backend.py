"""MJX backend: padded template == own model == MuJoCo C; no recompiles; NaN -> 0 + flag.

Physics here is converged (50 solver iterations) so that padding cannot change where an
unconverged solve stops (MJX-NOTES); horizons are short to keep CPU time small.
"""

import dataclasses

import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.cpu import CpuJob, rollout
from mjxevo.sim.mjx_backend import MjxSimulator, compile_count

CONVERGED = PhysicsConfig("converged", timestep=0.005, integrator="implicitfast", iterations=50, ls_iterations=50, tolerance=1e-10)
CONTROL = ControlConfig(duration=1.0)
FIT = FitnessConfig()
BODY = BodyConfig()
N = 4

# Stated tolerances (core position, m, over 1 s):
# Padded template vs the body's own unpadded MJX model.  On hills the two drift apart
# slowly even in float64 (2e-4 m after 1 s; 1.7e-3 m in float32): heightfield contacts
# are sensitive to the extra (inactive) constraint rows.  Measured, see docs/design.md.
PAD_TOL = {"flat": 1e-4, "hills": 5e-3}
C_TOL_BEFORE_CONTACT = 1e-5  # MJX vs MuJoCo C while airborne (same model, same integrator)
# MJX vs MuJoCo C overall: MJX's box-plane contact points differ from C's for thin boxes
# (servo2 is 2 mm thick), and MJX collides boxes with heightfield prisms differently from C
# (measured 12.8 cm over 1 s for one hills body): see docs/design.md.
C_TOL = {"flat": 0.05, "hills": 0.15}


def _terrain(env):
    # Hills with the first ridge under the robots, so that slopes are touched within 1 s.
    return TerrainConfig(env, first_ridge=0.3) if env == "hills" else TerrainConfig(env)


def _bodies(seed):
    rng = np.random.default_rng(seed)
    bodies = [random_body(rng, int(rng.integers(5, 11)), 4) for _ in range(N)]
    learned = rng.random((N, 40)).astype(np.float32)
    return bodies, learned


@pytest.fixture(scope="module", params=["flat", "hills"])
def padded(request):
    env = request.param
    bodies, learned = _bodies(3 if env == "flat" else 4)
    sim = MjxSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=N)
    batch = sim.stack(bodies, verify=True)
    fit, bad, traj, contacts = sim.rollout(batch, learned, record=True)
    return env, sim, bodies, learned, np.asarray(fit), np.asarray(bad), np.asarray(traj), np.asarray(contacts)


def test_template_pads_bodies(padded):
    env, sim, bodies, *_ = padded
    assert sim.template.n_hinges >= max(b.n_hinges for b in bodies)
    assert sim.template.n_geoms >= max(int((sim.body_model(b)[0].geom_bodyid > 0).sum()) for b in bodies)


def test_padded_equals_own_model_and_mujoco_c(padded):
    env, sim, bodies, learned, fit, bad, traj, _ = padded
    assert not bad.any()
    terrain = _terrain(env)
    for i in (0, 1):  # two bodies against their own unpadded template: one compile each
        own = MjxSimulator(BODY, terrain, CONVERGED, CONTROL, FIT, batch_size=1, geom_headroom=0, geom_headroom_factor=1.0, lookahead_adds=0)
        f_own, _, t_own, _ = own.rollout(own.stack([bodies[i]]), learned[i : i + 1], record=True)
        assert own.template.n_nodes == bodies[i].n_hinges + 1
        assert np.abs(np.asarray(t_own)[0] - traj[i]).max() < PAD_TOL[env]
    for i, body in enumerate(bodies):
        xml = body_to_mjcf(body, BODY, terrain, CONVERGED)
        c = rollout(CpuJob(xml, hinge_genes(body, learned[i]), body.neighbour_matrix()), CONTROL, FIT, BODY.geometry.joint_range, record=True)
        err = np.abs(c.trajectory[1:] - traj[i]).max(axis=1)
        assert err[0] < C_TOL_BEFORE_CONTACT  # the first 50 ms: falling freely under actuation
        assert err.max() < C_TOL[env]
        assert abs(c.fitness - fit[i]) < C_TOL[env]


def test_contact_cap_drops_only_empty_contact_slots(padded):
    """max_contacts keeps the deepest candidates: with fewer real contacts than the cap the
    rollout equals the uncapped one (the cap only removes empty constraint rows)."""
    env, sim, bodies, learned, fit, bad, traj, contacts = padded
    assert CONVERGED.max_contacts > 0 and 4 * sim.template.n_geoms > CONVERGED.max_contacts  # the cap is active
    uncapped = dataclasses.replace(CONVERGED, max_contacts=0, max_geom_pairs=0)
    free = MjxSimulator(BODY, _terrain(env), uncapped, CONTROL, FIT, batch_size=N)
    f_free, _, t_free, c_free = free.rollout(free.stack(bodies), learned, record=True)
    assert free.template.n_geoms == sim.template.n_geoms
    # The premise: the robots touch (and on hills, the ridge), but never with more than K points.
    c_free = np.asarray(c_free)
    assert 0 < c_free.max() < CONVERGED.max_contacts and contacts.max() < CONVERGED.max_contacts
    assert np.abs(np.asarray(t_free) - traj).max() < PAD_TOL[env]


def test_new_bodies_in_the_template_do_not_recompile(padded):
    env, sim, bodies, learned, fit, *_ = padded
    sim.rollout(sim.stack(bodies), learned)  # the production (non-recording) rollout: compiled once here
    before = compile_count()
    # Same bodies in another order, and a new body that fits the template.
    rng = np.random.default_rng(11)
    fresh = next(b for b in (random_body(rng, int(rng.integers(3, 7)), 4) for _ in range(200)) if sim.fits(b))
    growths = sim.template_growths
    f2, bad2 = sim.rollout(sim.stack([fresh] + bodies[::-1][1:]), learned[[0, 2, 1, 0]])
    f3, _ = sim.rollout(sim.stack(bodies[::-1]), learned[::-1])
    assert compile_count() == before and sim.template_growths == growths
    assert np.allclose(np.asarray(f3)[::-1], fit, atol=1e-6)


def test_nonfinite_physics_gives_zero_and_flag(padded):
    env, sim, bodies, learned, *_ = padded
    bad_learned = learned.copy()
    bad_learned[1] = np.nan
    f, bad = sim.rollout(sim.stack(bodies), bad_learned)
    f, bad = np.asarray(f), np.asarray(bad)
    assert bad[1] and f[1] == 0.0
    assert not bad[[0, 2, 3]].any()
