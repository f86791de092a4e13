"""Body genotype: overlaps impossible, JSON round trip, controller layout, SPEC geometry and mass."""

import mujoco
import numpy as np
import pytest

from mjxevo.body import BRICK, CORE, HINGE, Body, Module, random_body
from mjxevo.body.genotype import FACE_DIRECTIONS
from mjxevo.body.layout import layout, total_mass
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ModuleGeometry, TerrainConfig

GEOM = ModuleGeometry()


def test_random_bodies_never_overlap_and_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 31))
        body = random_body(rng, n, n_controllers=int(rng.integers(1, 9)))
        cells = body.cells()
        assert len(set(cells)) == len(cells)
        assert body.n_modules <= n and body.is_valid(max_modules=30)
        again = Body.from_json(body.to_json())
        assert again.to_json() == body.to_json()
        assert again.cells() == cells


def test_free_slots_exclude_occupied_cells():
    # A ring of bricks around the core's front-left corner: the last slot closing the ring is taken.
    core = Module(CORE)
    core.children["front"] = Module(BRICK, children={"left": Module(BRICK)})
    core.children["left"] = Module(BRICK)
    body = Body(core)
    slots = body.free_slots()
    occupied = set(body.cells())
    for path, face in slots:
        placed = {p.path: p for p in body.placed()}[path]
        cell = tuple(np.asarray(placed.cell) + placed.rotation_matrix @ FACE_DIRECTIONS[face])
        assert cell not in occupied
    assert (1, 1, 0) in occupied
    assert all(p.cell != (1, 1, 0) or p.path == ("front", "left") for p in body.placed())


def test_overlapping_genotype_is_invalid():
    core = Module(CORE)
    core.children["front"] = Module(BRICK, children={"left": Module(BRICK)})
    core.children["left"] = Module(BRICK, children={"right": Module(BRICK)})  # lands on (1, 1, 0) too
    assert not Body(core).is_valid()


def test_bad_module_fields_are_rejected():
    with pytest.raises(ValueError, match="allowed"):
        Module("wheel")
    with pytest.raises(ValueError, match="rotation"):
        Module(BRICK, rotation=4)
    with pytest.raises(ValueError, match="child face"):
        Module(HINGE, children={"left": Module(BRICK)})


def test_controller_layout_and_neighbours():
    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=3, children={"front": Module(HINGE, controller=1)})
    core.children["back"] = Module(HINGE, controller=3)
    body = Body(core, n_controllers=4)
    assert body.used_controller_sets() == [1, 3]
    assert body.learn_dimension() == 10
    assert body.hinge_set_slots().tolist() == [1, 0, 1]
    nb = body.neighbour_matrix(2)
    # cells: front hinge (1,0,0), its child (2,0,0), back hinge (-1,0,0)
    assert nb.tolist() == [[False, True, True], [True, False, False], [True, False, False]]


def test_exported_geometry_and_mass_match_spec():
    """Every module box and mass of a random body, against SPEC 1's numbers as literals
    (catches a wrong default in config.py, which a comparison with the defaults would not)."""
    rng = np.random.default_rng(5)
    body = random_body(rng, 15, 2)
    n_bricks = sum(m.type == BRICK for m in body.modules())
    expected_mass = 0.250 + n_bricks * 0.030 + body.n_hinges * (0.011 + 0.058 + 0.020)
    lay = layout(body, GEOM)
    assert total_mass(lay) == pytest.approx(expected_mass)
    xml = body_to_mjcf(body, BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["reference"])
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.body_mass[1:].sum() == pytest.approx(expected_mass, rel=1e-9)
    assert m.nu == 2 * body.n_hinges and m.nsensor == body.n_hinges
    # SPEC 6: the reference physics.
    assert m.opt.timestep == 0.001 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and m.opt.iterations == 100 and m.opt.tolerance == 1e-8
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert np.allclose(m.jnt_range[1:], [-1.047197551, 1.047197551])
    # SPEC 1: the torque limit bounds the joint's total actuator torque, not each actuator.
    assert np.allclose(m.jnt_actfrcrange[1:], [-0.948013269, 0.948013269]) and m.jnt_actfrclimited[1:].all()
    assert not m.actuator_forcelimited.any()
    assert np.allclose(m.dof_armature[6:], 0.02)
    # Position servo kp = 5 (force 5 (ctrl - q)), velocity servo kv = 0.05 (force 0.05 (ctrl - qdot)).
    assert np.allclose(m.actuator_gainprm[0::2, 0], 5.0) and np.allclose(m.actuator_biasprm[0::2, :3], [0, -5.0, 0])
    assert np.allclose(m.actuator_gainprm[1::2, 0], 0.05) and np.allclose(m.actuator_biasprm[1::2, :3], [0, 0, -0.05])
    # Contacts: MuJoCo defaults (condim 3, friction 1 / 0.005 / 0.0001).
    assert (m.geom_condim == 3).all() and np.allclose(m.geom_friction, [1, 0.005, 0.0001])
    sizes = {tuple(np.round(2 * s, 7)) for s in m.geom_size[1:]}
    spec_boxes = {(0.089,) * 3, (0.0603,) * 3, (0.018, 0.053, 0.0165891), (0.0583, 0.0512, 0.020), (0.002, 0.053, 0.053)}
    assert sizes <= {tuple(np.round(b, 7)) for b in spec_boxes} and (0.089, 0.089, 0.089) in sizes
    assert np.allclose(m.site_size, 0.035)  # touch sensor boxes


def test_hinge_chain_distances_follow_spec():
    """Core -> hinge -> brick along +x, every offset of SPEC 1 as a literal, on the exported
    MuJoCo model: frame centre at slot + 0.009, joint at slot + 0.034525, servo1 at joint +
    0.018, servo2 at joint + 0.04815, the next slot at joint + 0.04915, the touch site 0.08
    along the link.  The core's front slot is 0.0445 from its centre."""
    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=0, children={"front": Module(BRICK)})
    m = mujoco.MjModel.from_xml_string(body_to_mjcf(Body(core), BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["fast"]))
    link = 2  # world 0, core cluster 1, the hinge's moving link 2
    assert m.body_parentid[link] == 1
    np.testing.assert_allclose(m.body_pos[link], [0.0445 + 0.034525, 0, 0], atol=1e-12)
    core_geoms = {round(float(2 * m.geom_size[g][0]), 7): m.geom_pos[g] for g in np.flatnonzero(m.geom_bodyid == 1)}
    np.testing.assert_allclose(core_geoms[0.018], [0.0445 + 0.009, 0, 0], atol=1e-12)  # hinge frame
    link_geoms = {round(float(2 * m.geom_size[g][0]), 7): m.geom_pos[g] for g in np.flatnonzero(m.geom_bodyid == link)}
    np.testing.assert_allclose(link_geoms[0.0583], [0.018, 0, 0], atol=1e-12)  # servo1
    np.testing.assert_allclose(link_geoms[0.002], [0.04815, 0, 0], atol=1e-12)  # servo2
    np.testing.assert_allclose(link_geoms[0.0603], [0.04915 + 0.0603 / 2, 0, 0], atol=1e-12)  # brick past the next slot
    np.testing.assert_allclose(m.site_pos[0], [0.08, 0, 0], atol=1e-12)
    assert m.jnt_axis[1].tolist() == [0, 1, 0]  # the joint axis is local y
    # Masses per rigid body: core 0.25 + frame 0.011; link: servo1 0.058 + servo2 0.020 + brick 0.030.
    assert m.body_mass[1] == pytest.approx(0.261) and m.body_mass[link] == pytest.approx(0.108)


def test_spawn_puts_bounding_box_bottom_above_ground():
    rng = np.random.default_rng(2)
    for env in ("flat", "hills"):
        body = random_body(rng, 12, 1)
        m = mujoco.MjModel.from_xml_string(body_to_mjcf(body, BodyConfig(), TerrainConfig(env), PHYSICS_PRESETS["fast"]))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        # Bottom of each robot box: centre z minus its half extent along world z.
        lows = [d.geom_xpos[g][2] - (np.abs(d.geom_xmat[g].reshape(3, 3)) @ m.geom_size[g])[2] for g in np.flatnonzero(m.geom_bodyid > 0)]
        assert min(lows) == pytest.approx(0.1, abs=1e-9)
        assert d.qpos[0] == 0 and d.qpos[1] == 0


def test_module_walk_is_the_placement_order():
    rng = np.random.default_rng(5)
    for _ in range(50):
        b = random_body(rng, int(rng.integers(1, 31)), 4)
        walked = list(b.modules())
        assert [id(m) for m in walked] == [id(p.module) for p in b.placed()]
        assert b.n_modules == len(b.placed()) and b.n_hinges == len(b.hinges())


def test_placement_tables_equal_the_matrix_products():
    """`placed()` reads each child's rotation and grid step off the tables of `grid`; they
    must equal the convention's products (parent @ FACE_ROTATION[face] @ Rx(turns), and the
    parent's rotation applied to the face direction).  Catches tables composed in the other
    order (FACE_ROTATION @ parent), a quarter turn read the wrong way, or a wrong step."""
    from mjxevo.body.grid import FACE_ROTATION, rx

    rng = np.random.default_rng(5)
    for _ in range(200):
        body = random_body(rng, int(rng.integers(2, 31)), 3)
        placed = body.placed()
        for p in placed[1:]:
            parent = placed[p.parent_index]
            face = p.path[-1]
            expected = parent.rotation_matrix @ FACE_ROTATION[face] @ rx(p.module.rotation)
            assert (p.rotation_matrix == expected).all()
            assert p.cell == tuple(int(c) for c in np.asarray(parent.cell) + parent.rotation_matrix @ FACE_DIRECTIONS[face])


def test_contact_timeconst_softens_every_contact():
    """PhysicsConfig.contact_timeconst: every geom (robot and terrain) carries solref (tc, 1), so
    every contact does; 0 keeps MuJoCo's default (0.02 s, 1).  Catches a setting applied to the
    robot only (a ridge contact would mix the terrain's default in) or not at all."""
    import dataclasses

    body = random_body(np.random.default_rng(2), 8, 2)
    euler = PHYSICS_PRESETS["euler"]
    for tc, expected in ((0.0, 0.02), (0.04, 0.04)):
        xml = body_to_mjcf(body, BodyConfig(), TerrainConfig("hills"), dataclasses.replace(euler, contact_timeconst=tc))
        m = mujoco.MjModel.from_xml_string(xml)
        assert np.allclose(m.geom_solref, [expected, 1.0]), (tc, np.unique(m.geom_solref, axis=0))
        assert (m.geom_bodyid == 0).sum() > 1  # the ridges are terrain geoms too


def test_several_adds_at_once_are_add_random_module_repeated():
    """`add_random_modules` (a template growth's look-ahead) makes the same bodies with the
    same draws as `add_random_module` called once per add under the module cap, for 1-4
    adds: catches slots out of `free_slots` order after the first add (the new module's faces
    in the wrong place), a taken cell left free, and a cap counted wrong."""
    from mjxevo.body.genotype import add_random_module, add_random_modules

    rng = np.random.default_rng(0)
    bodies = [random_body(rng, int(rng.integers(1, 30)), int(rng.integers(1, 5))) for _ in range(600)]
    for count in (1, 2, 3, 4):
        for cap in (None, 12, 30):
            one, many = np.random.default_rng(count), np.random.default_rng(count)
            for b in bodies:
                expected, got = b.copy(), b.copy()
                for _ in range(count):
                    if cap is None or expected.n_modules < cap:
                        add_random_module(expected, one, 0.5)
                add_random_modules(got, many, count, 0.5, cap)
                assert got.to_json() == expected.to_json()
            assert one.integers(1 << 30) == many.integers(1 << 30)  # the same number of draws
