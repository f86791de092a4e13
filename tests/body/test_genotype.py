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
    rng = np.random.default_rng(5)
    body = random_body(rng, 15, 2)
    n_bricks = sum(m.type == BRICK for m in body.modules())
    expected_mass = GEOM.core_mass + n_bricks * GEOM.brick_mass + body.n_hinges * (GEOM.hinge_frame_mass + GEOM.servo1_mass + GEOM.servo2_mass)
    lay = layout(body, GEOM)
    assert total_mass(lay) == pytest.approx(expected_mass)
    xml = body_to_mjcf(body, BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["reference"])
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.body_mass[1:].sum() == pytest.approx(expected_mass, rel=1e-9)
    assert m.nu == 2 * body.n_hinges and m.nsensor == body.n_hinges
    assert m.opt.timestep == 0.001 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert np.allclose(m.jnt_range[1:], [-GEOM.joint_range, GEOM.joint_range])
    # SPEC 1: the torque limit bounds the joint's total actuator torque, not each actuator.
    assert np.allclose(m.jnt_actfrcrange[1:], [-0.948013269, 0.948013269]) and m.jnt_actfrclimited[1:].all()
    assert not m.actuator_forcelimited.any()
    sizes = sorted({tuple(np.round(2 * s, 7)) for s in m.geom_size[1:]})
    allowed = {tuple(np.round(s, 7)) for s in [(GEOM.core_size,) * 3, (GEOM.brick_size,) * 3, GEOM.hinge_frame_size, GEOM.servo1_size, GEOM.servo2_size]}
    assert set(sizes) <= allowed


def test_hinge_chain_distances_follow_spec():
    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=0, children={"front": Module(BRICK)})
    lay = layout(Body(core), GEOM)
    hinge = lay.clusters[1]
    slot = GEOM.core_size / 2
    assert hinge.world_pos[0] == pytest.approx(slot + GEOM.hinge_joint_offset)
    brick = hinge.geoms[-1]
    assert brick.role == "brick"
    assert hinge.world_pos[0] + brick.pos[0] == pytest.approx(slot + GEOM.hinge_joint_offset + GEOM.hinge_next_slot_offset + GEOM.brick_size / 2)
    frame = [g for g in lay.clusters[0].geoms if g.role == "hinge_frame"][0]
    assert frame.pos[0] == pytest.approx(slot + GEOM.hinge_frame_offset)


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
