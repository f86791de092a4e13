"""MJX backend: padded template == own model == MuJoCo C; no recompiles; NaN -> 0 + flag;
self-contacts and ridge contacts both survive the pair cull; parked geoms never collide.

Physics here is converged (50 solver iterations) so that padding cannot change where an
unconverged solve stops (MJX-NOTES); horizons are short to keep CPU time small.  Every
parity tolerance comes with its null: the same comparison against the same bodies with
dead actuators (zero gains) must fail it, so a tolerance cannot pass a robot that does
not act.  Self-collision is on (the default, SPEC 1).
"""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjxevo.body import random_body
from mjxevo.body.genotype import Body
from mjxevo.body.layout import layout
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
from mjxevo.control import hinge_genes
from mjxevo.sim.templates import template as tmpl
from mjxevo.sim.backends.cpu import CpuJob, compiled_model, rollout
from mjxevo.sim.backends.mjx_backend import MjxSimulator, compile_count

CONVERGED = PhysicsConfig("converged", timestep=0.005, integrator="implicitfast", iterations=50, ls_iterations=50, tolerance=1e-10)
CONTROL = ControlConfig(duration=1.0)
FIT = FitnessConfig()
BODY = BodyConfig()
N = 4

# Stated tolerances, each measured on these bodies next to its null (dead actuators):
# Padded template vs the body's own unpadded MJX model (core position, m, over 1 s).  On
# hills the two drift apart slowly even in float64 (2e-4 m after 1 s; 1.7e-3 m in float32).
PAD_TOL = {"flat": 1e-4, "hills": 5e-3}
# MJX vs MuJoCo C while airborne (the 2-4 ticks before the first contact): same model, same
# integrator; measured <= 1.4e-5 m flat (2 ticks) and <= 4.2e-5 m hills (3-4 ticks; float32
# MJX), dead actuators >= 4.4e-5 m flat and >= 4.3e-4 m hills.
AIRBORNE_TOL = {"flat": 2.5e-5, "hills": 1e-4}
# MJX vs MuJoCo C, hinge angles (rad) over the first 0.25 s (landing included): joint angles
# are what actuation changes most; measured <= 0.015 rad, dead actuators >= 0.36 rad.  Later
# MJX's contact points (below) let the gaits part: 0.27 rad after 1 s, near the null's 0.36.
JOINT_TICKS = 5
JOINT_TOL = {"flat": 0.05, "hills": 0.05}
# MJX vs MuJoCo C, core position overall: MJX's box-plane contact points differ from C's for
# thin boxes (servo2 is 2 mm thick), up to 3.1 cm over 1 s, as much as actuation moves these
# bodies (dead actuators: 0.8-6 cm flat, 2-24 cm hills): this bound catches gross errors
# (masses, gravity, a wrong terrain), not actuation; the joint and airborne comparisons do.
C_TOL = {"flat": 0.05, "hills": 0.15}


def _terrain(env):
    # Hills with the first ridge under the robots, so that slopes are touched within 1 s.
    return TerrainConfig(env, first_ridge=0.3) if env == "hills" else TerrainConfig(env)


def _bodies(seed):
    rng = np.random.default_rng(seed)
    bodies = [random_body(rng, int(rng.integers(5, 11)), 4, geometry=BODY.geometry) for _ in range(N)]
    learned = rng.random((N, 40)).astype(np.float32)
    return bodies, learned


def _dead(batch):
    """The same stacked batch with every actuator gain and bias zeroed (limp joints): per-body
    values, so the compiled rollout is reused."""
    m = batch.model
    return dataclasses.replace(batch, model=m.replace(actuator_gainprm=0 * m.actuator_gainprm, actuator_biasprm=0 * m.actuator_biasprm))


def c_model(env, body, physics, dead=False):
    """(xml, MuJoCo C model) of one body alone; ``dead``: every actuator's gain and bias zeroed
    (a fresh model: the compiled one is cached and shared)."""
    xml = body_to_mjcf(body, BODY, _terrain(env), physics)
    if not dead:
        return xml, compiled_model(xml)
    model = mujoco.MjModel.from_xml_string(xml)
    model.actuator_gainprm[:] = 0
    model.actuator_biasprm[:] = 0
    return xml, model


def _c_run(env, body, learned, dead=False):
    """MuJoCo C: core positions [T, 3], hinge angles [T, h] after each tick, fitness."""
    xml, model = c_model(env, body, CONVERGED, dead)
    joints = []
    r = rollout(CpuJob(xml, hinge_genes(body, learned), body.neighbour_matrix()), CONTROL, FIT, BODY.geometry.joint_range,
                record=True, model=model, observer=lambda tick, d: joints.append(d.qpos[7:].copy()) if tick >= 0 else None)
    return r.trajectory[1:], np.array(joints), r.fitness


@pytest.fixture(scope="module", params=["flat", "hills"])
def padded(request):
    env = request.param
    bodies, learned = _bodies(3 if env == "flat" else 4)
    sim = MjxSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=N)
    batch = sim.stack(bodies, verify=True)
    fit, bad, traj, contacts, angles = (np.asarray(v) for v in sim.rollout(batch, learned, record="joints"))
    # The template's hinge angles of each body, in the body's own hinge order.
    slots = [tmpl.hinge_slots(sim.template, tmpl.embed(sim.template, layout(b, BODY.geometry))) for b in bodies]
    joints = [angles[i][:, s] for i, s in enumerate(slots)]
    c = [_c_run(env, b, learned[i]) for i, b in enumerate(bodies)]
    c_dead = [_c_run(env, b, learned[i], dead=True) for i, b in enumerate(bodies)]
    return dict(env=env, sim=sim, batch=batch, bodies=bodies, learned=learned, fit=fit, bad=bad, traj=traj, contacts=contacts,
                joints=joints, c=c, c_dead=c_dead)


def test_template_pads_bodies(padded):
    sim, bodies = padded["sim"], padded["bodies"]
    assert sim.template.n_hinges >= max(b.n_hinges for b in bodies)
    assert sim.template.n_geoms >= max(int((sim.compiled_model(b)[0].geom_bodyid > 0).sum()) for b in bodies)


def test_padded_equals_own_model_and_dead_actuators_fail(padded):
    """Catches padding that changes the physics (parked geoms colliding, masses, gains of the
    wrong slot); the null (the own model with dead actuators) must fail the same tolerance."""
    r = padded
    env = r["env"]
    assert not r["bad"].any()
    for i in (0,):  # a body against its own unpadded template (one compile per body: suite time)
        own = MjxSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=1, geom_headroom=0, geom_headroom_factor=1.0, lookahead_adds=0)
        batch = own.stack([r["bodies"][i]])
        _, _, t_own, _ = own.rollout(batch, r["learned"][i : i + 1], record=True)
        _, _, t_dead, _ = own.rollout(_dead(batch), r["learned"][i : i + 1], record=True)
        assert own.template.n_nodes == r["bodies"][i].n_hinges + 1
        assert np.abs(np.asarray(t_own)[0] - r["traj"][i]).max() < PAD_TOL[env]
        assert np.abs(np.asarray(t_dead)[0] - r["traj"][i]).max() > PAD_TOL[env]


def test_mjx_equals_mujoco_c_and_dead_actuators_fail(padded):
    """MJX vs MuJoCo C on the same bodies: airborne core positions, hinge angles throughout,
    core positions and fitness within the gross bound.  Nulls: C with dead actuators fails the
    airborne and the joint tolerance.  Catches a controller that does not drive the joints, a
    hinge order that differs between backends, a wrong torque limit or servo gain in MJX."""
    r = padded
    env = r["env"]
    for i in range(N):
        c_traj, c_joints, c_fit = r["c"][i]
        d_traj, d_joints, _ = r["c_dead"][i]
        airborne = int(np.argmax(r["contacts"][i] > 0))  # ticks before MJX's first contact
        assert airborne >= 1  # premise: spawned above the ground
        assert np.abs(c_traj[:airborne] - r["traj"][i][:airborne]).max() < AIRBORNE_TOL[env]
        assert np.abs(d_traj[:airborne] - r["traj"][i][:airborne]).max() > AIRBORNE_TOL[env]
        assert np.abs(c_joints[:JOINT_TICKS] - r["joints"][i][:JOINT_TICKS]).max() < JOINT_TOL[env]
        assert np.abs(d_joints[:JOINT_TICKS] - r["joints"][i][:JOINT_TICKS]).max() > JOINT_TOL[env]
        assert np.abs(c_traj - r["traj"][i]).max() < C_TOL[env]
        assert abs(c_fit - r["fit"][i]) < C_TOL[env]


def test_contact_cap_drops_only_empty_contact_slots(padded):
    """max_contacts keeps the deepest candidates: with fewer real contacts than the cap the
    rollout equals the uncapped one (the cap only removes empty constraint rows); and the
    pair cull (128 per group) equals a cull of 512, beyond any rank a real contact needed
    (197, bench/RESULTS.md; no cull at all would collide thousands of box pairs per step)."""
    env, sim, bodies, learned, traj, contacts = (padded[k] for k in ("env", "sim", "bodies", "learned", "traj", "contacts"))
    assert CONVERGED.max_contacts > 0 and 4 * sim.template.n_geoms > CONVERGED.max_contacts  # the cap is active
    uncapped = dataclasses.replace(CONVERGED, max_contacts=0, max_geom_pairs=512)
    free = MjxSimulator(BODY, _terrain(env), uncapped, CONTROL, FIT, batch_size=N)
    f_free, _, t_free, c_free = free.rollout(free.stack(bodies), learned, record=True)
    assert free.template.n_geoms == sim.template.n_geoms
    # The premise: the robots touch (and on hills, the ridge), but never with more than K points.
    c_free = np.asarray(c_free)
    assert 0 < c_free.max() < CONVERGED.max_contacts and contacts.max() < CONVERGED.max_contacts
    assert np.abs(np.asarray(t_free) - traj).max() < PAD_TOL[env]


def test_new_bodies_in_the_template_do_not_recompile(padded):
    """Catches a static argument or shape that follows the batch's bodies (a recompile per
    batch) and a template regrown for bodies it already hosts.

    The rollout here is the fixture's (record="joints"), already compiled: the production
    one (record=False) is the same function of the same batch with fewer outputs, and a
    compile costs ~40 s per terrain on 2 cores (test_stream_backends counts its compiles)."""
    sim, bodies, learned, fit = (padded[k] for k in ("sim", "bodies", "learned", "fit"))
    sim.rollout(sim.stack(bodies), learned, record="joints")  # a batch stacked without verify: the same program
    before = compile_count()
    # Same bodies in another order, and a new body that fits the template.
    rng = np.random.default_rng(11)
    fresh = next(b for b in (random_body(rng, int(rng.integers(3, 7)), 4) for _ in range(200)) if sim.fits(b))
    growths = sim.template_growths
    f2, bad2 = sim.rollout(sim.stack([fresh] + bodies[::-1][1:]), learned[[0, 2, 1, 0]], record="joints")[:2]
    f3, _ = sim.rollout(sim.stack(bodies[::-1]), learned[::-1], record="joints")[:2]
    assert compile_count() == before and sim.template_growths == growths
    assert np.allclose(np.asarray(f3)[::-1], fit, atol=1e-6)


def test_nonfinite_physics_gives_zero_and_flag(padded):
    sim, bodies, learned = (padded[k] for k in ("sim", "bodies", "learned"))
    bad_learned = learned.copy()
    bad_learned[1] = np.nan
    f, bad = sim.rollout(sim.stack(bodies), bad_learned, record="joints")[:2]  # the fixture's program
    f, bad = np.asarray(f), np.asarray(bad)
    assert bad[1] and f[1] == 0.0
    assert not bad[[0, 2, 3]].any()


# A body whose boxes interpenetrate at rest (the EA never makes one; the simulator takes it):
# a link's brick sits 14.35 mm deep in the servo of a sibling hinge's link (MuJoCo C agrees).
OVERLAPPING = ('{"core":{"children":{"down":{"controller":0,"rotation":1,"type":"hinge"},"left":{"children":{"right":{"children":'
               '{"front":{"children":{"up":{"rotation":3,"type":"brick"}},"rotation":0,"type":"brick"}},"controller":0,"rotation":1,'
               '"type":"hinge"}},"rotation":1,"type":"brick"},"up":{"controller":0,"rotation":2,"type":"hinge"}},"type":"core"},"n_controllers":1}')


def _sink_into_terrain(body, terrain, depth=1e-3) -> float:
    """How far to lower the spawned body (m) for its lowest point to sit ``depth`` inside
    the terrain (MuJoCo C distances; a few steps on slopes, where vertical > shortest gap)."""
    m = mujoco.MjModel.from_xml_string(body_to_mjcf(body, BODY, terrain, CONVERGED))
    d = mujoco.MjData(m)
    robot, ground = np.flatnonzero(m.geom_bodyid > 0), np.flatnonzero(m.geom_bodyid == 0)
    sink = 0.0
    for _ in range(20):
        d.qpos[:] = m.qpos0
        d.qpos[2] -= sink
        mujoco.mj_forward(m, d)
        gap = min(mujoco.mj_geomDistance(m, d, int(g), int(t), 1.0, None) for g in robot for t in ground)
        if gap <= -depth + 1e-5:
            return sink
        sink += gap + depth
    raise AssertionError("could not press the body into the terrain")


def _contacts_at_rest(sim, body, sink, physics=CONVERGED):
    """MJX and MuJoCo C contacts of ``body`` (in ``sim``'s template) at rest, lowered by
    ``sink`` below its spawn height: per backend (robot-robot depths, touched terrain geoms),
    and MJX's (geom pairs, dist) with a parked flag."""
    from mjxevo.sim.backends.mjx_backend import _parked

    batch = sim.stack([body])
    mx = jax.tree.map(lambda x: x[0], batch.model)
    d = mjx.make_data(mx)
    qpos = np.asarray(mx.qpos0).copy()
    qpos[2] -= sink
    d = jax.jit(mjx.forward)(mx, d.replace(qpos=qpos))
    m = sim.compiled_model(body)[0]
    c = d._impl.contact
    geom, dist, active = np.asarray(c.geom), np.asarray(c.dist), np.asarray(c.dist < c.includemargin)
    robot, parked = m.geom_bodyid > 0, _parked(m)
    mjx_self = sorted(-dist[active & robot[geom].all(1)])
    mjx_terrain = set(geom[active & ~robot[geom].all(1)].min(1).tolist())
    cm = mujoco.MjModel.from_xml_string(body_to_mjcf(body, BODY, sim.terrain, physics))
    cd = mujoco.MjData(cm)
    cd.qpos[:] = cm.qpos0
    cd.qpos[2] -= sink
    mujoco.mj_forward(cm, cd)
    con = cd.contact[: cd.ncon]
    c_robot = cm.geom_bodyid > 0
    c_self = sorted(-x.dist for x in con if c_robot[x.geom1] and c_robot[x.geom2] and x.dist < 0)
    c_terrain = {int(min(x.geom1, x.geom2)) for x in con if not (c_robot[x.geom1] and c_robot[x.geom2]) and x.dist < 0}
    return (mjx_self, mjx_terrain), (c_self, c_terrain), (geom, dist, parked[geom].any(1))


@pytest.mark.parametrize("env", ["flat", "hills"])
def test_self_contacts_and_terrain_contacts_both_survive_the_cull(env):
    """The overlapping body pressed 1 mm into the terrain (on hills: into the first ridge's
    slope), among bigger bodies: MJX keeps its self-contact (as deep as MuJoCo C finds it) and
    touches the same terrain geoms as C.  Catches robot-robot pairs culled away (on hills,
    40-m-wide ridge boxes rank first by bounding sphere: one cull group for both kinds would
    keep no robot-robot pair) and ridge pairs crowded out by robot-robot ones."""
    bodies, _ = _bodies(3)
    sim = MjxSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=1)
    body = Body.from_json(OVERLAPPING)
    sim.fit(bodies + [body])
    (mjx_self, mjx_terrain), (c_self, c_terrain), _ = _contacts_at_rest(sim, body, _sink_into_terrain(body, sim.terrain))
    assert c_self and c_terrain  # premise: C finds both kinds
    assert mjx_self and max(mjx_self) == pytest.approx(max(c_self), abs=1e-4) == pytest.approx(0.01435, abs=1e-4)
    assert mjx_terrain == c_terrain
    if env == "hills":
        assert len(c_terrain - {0}) >= 1  # a ridge box (geom 0 is the ground plane)


def test_parked_geoms_never_fill_the_contact_cap():
    """A small body in a large template, pressed 1 mm into the ground: every contact slot that
    the `max_contacts` cap keeps and that involves a parked geom has positive distance, and the
    real ground contacts are there.  Catches parked geoms placed on top of each other (their
    2-mm boxes overlap by 2 mm, deeper than a resting contact, and filled all 32 slots)."""
    from mjxevo.body.genotype import BRICK, CORE, HINGE, Module

    bodies, _ = _bodies(3)
    sim = MjxSimulator(BODY, TerrainConfig("flat"), CONVERGED, CONTROL, FIT, batch_size=1)
    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=0, children={"front": Module(BRICK)})
    tiny = Body(core, n_controllers=4)
    sim.fit(bodies + [tiny])
    assert sim.template.n_geoms - 5 > 20  # premise: many parked slots around a 5-box body
    (_, mjx_terrain), (_, c_terrain), (geom, dist, parked) = _contacts_at_rest(sim, tiny, _sink_into_terrain(tiny, sim.terrain))
    assert len(dist) == CONVERGED.max_contacts
    assert (dist[parked] > 0).all()
    assert mjx_terrain == c_terrain == {0} and (dist[~parked] < 0).sum() >= 4


def test_mjx_refuses_physics_it_would_not_run():
    """MJX's JAX implementation has no no-slip pass: asked for no-slip iterations (issue 21's
    `euler-noslip`) the backend refuses, naming the setting and the backends that run them,
    instead of silently simulating other physics.  Catches the silent drop."""
    noslip = dataclasses.replace(CONVERGED, name="converged-noslip", noslip_iterations=10)
    with pytest.raises(ValueError, match="noslip_iterations.*warp or mujoco"):
        MjxSimulator(BODY, TerrainConfig("flat"), noslip, CONTROL, FIT, batch_size=2)
    MjxSimulator(BODY, TerrainConfig("flat"), CONVERGED, CONTROL, FIT, batch_size=2)  # without them it builds
