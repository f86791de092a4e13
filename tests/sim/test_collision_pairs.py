"""MJX's collision pairs enumerated with numpy (mjxevo.sim.templates.collision_pairs) against MJX's own
loops: the same pairs in the same order, the same groups, and the same put_model.

The models: the template's on box hills and on flat ground (with and without
self-collision), and a small model that exercises every rule MJX applies (a welded body, a
parent and child, an excluded body pair, a geom that collides with nothing, contype and
conaffinity that share no bit, a plane against a plane, a heightfield, a mesh).  Each rule changes
that model's pairs (checked here with MJX's own function), so a numpy enumeration that drops
any rule fails the comparison.
"""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset
from mjxevo.sim.templates import collision_pairs as cp
from mjxevo.sim.backends.mjx_backend import MjxSimulator

RULES = """
<mujoco>
  <asset>
    <hfield name="h" nrow="5" ncol="5" size="1 1 0.2 0.1"/>
    <mesh name="tetra" vertex="0 0 0  .1 0 0  0 .1 0  0 0 .1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <geom name="floor2" type="plane" size="5 5 0.1" pos="0 0 -1"/>
    <geom name="field" type="hfield" hfield="h" pos="3 0 0"/>
    <body name="a" pos="0 0 1">
      <freejoint/>
      <geom type="box" size=".1 .1 .1"/>
      <geom type="sphere" size=".05" pos=".2 0 0" contype="2" conaffinity="2"/>
      <body name="a_child" pos=".3 0 0">
        <joint type="hinge"/>
        <geom type="capsule" size=".03 .1"/>
        <body name="a_welded" pos=".2 0 0">
          <geom type="box" size=".05 .05 .05"/>
        </body>
        <body name="a_grandchild" pos="0 .3 0">
          <joint type="hinge"/>
          <geom type="sphere" size=".05"/>
          <geom type="sphere" size=".05" pos="0 .1 0" contype="0" conaffinity="0"/>
        </body>
      </body>
    </body>
    <body name="b" pos="1 0 1">
      <freejoint/>
      <geom type="box" size=".1 .1 .1" priority="1" condim="1"/>
      <geom type="ellipsoid" size=".1 .05 .05" pos="0 .2 0" contype="4" conaffinity="4"/>
    </body>
    <body name="c" pos="2 0 1">
      <freejoint/>
      <geom type="sphere" size=".1" condim="4"/>
      <geom type="mesh" mesh="tetra" pos="0 .2 0"/>
    </body>
  </worldbody>
  <contact><exclude body1="b" body2="c"/></contact>
</mujoco>
"""


def _same(m):
    """Ours and MJX's pairs and groups of ``m`` are the same, in the same order."""
    assert list(cp.geom_pairs(m)) == list(cp._MJX_GEOM_PAIRS(m))
    ours, theirs = cp.geom_groups(m), cp._MJX_GEOM_GROUPS(m)
    assert list(ours) == list(theirs)
    assert all(ours[k] == theirs[k] for k in theirs)


def test_every_rule_of_mjx_is_followed():
    m = mujoco.MjModel.from_xml_string(RULES)
    _same(m)
    # The model exercises each rule: without it, MJX's own pairs would change.
    pairs = len(list(cp._MJX_GEOM_PAIRS(m)))
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    assert len(list(cp._MJX_GEOM_PAIRS(m))) > pairs  # parent-child pairs come back
    _same(m)
    no_exclude = mujoco.MjModel.from_xml_string(RULES.replace('<exclude body1="b" body2="c"/>', ""))
    assert len(list(cp._MJX_GEOM_PAIRS(no_exclude))) > pairs
    _same(no_exclude)
    shared_bits = mujoco.MjModel.from_xml_string(RULES.replace('contype="4" conaffinity="4"', 'contype="1" conaffinity="1"'))
    assert len(list(cp._MJX_GEOM_PAIRS(shared_bits))) != pairs
    _same(shared_bits)


@pytest.fixture(scope="module", params=[("hills", True), ("flat", True), ("hills", False)], ids=["hills", "flat", "hills-no-self-collision"])
def template_model(request):
    env, self_collision = request.param
    body_cfg = BodyConfig(self_collision=self_collision)
    terrain = TerrainConfig(name=env)
    sim = MjxSimulator(body_cfg, terrain, physics_preset("euler"), ControlConfig(), FitnessConfig(), 4)
    rng = np.random.default_rng(5)
    bodies = [random_body(rng, int(rng.integers(5, 20)), 2, geometry=body_cfg.geometry) for _ in range(60)]
    assert not sim.fit(bodies, bodies)
    return sim.written_model(bodies[0], terrain)[0]


def test_template_pairs_and_groups_are_mjxs(template_model):
    _same(template_model)
    assert len(list(cp.geom_pairs(template_model))) > 1000  # a template's worth of pairs


def test_put_model_checks_what_mjx_checks():
    """`validation_pairs` keeps every pair of types and every mesh and heightfield pair, so
    put_model checks the same and fails the same way.  Catches a subset that drops a pair of
    types (an unsupported pair would then pass unnoticed) or a mesh pair (its mesh data)."""
    m = mujoco.MjModel.from_xml_string(RULES)
    full, subset = list(cp._MJX_GEOM_PAIRS(m)), list(cp.validation_pairs(m))
    kinds = lambda pairs: {(int(m.geom_type[a]), int(m.geom_type[b])) for a, b, _ in pairs}  # noqa: E731
    assert kinds(subset) == kinds(full) and len(subset) < len(full)
    special = {int(mujoco.mjtGeom.mjGEOM_MESH), int(mujoco.mjtGeom.mjGEOM_HFIELD)}
    assert [p for p in full if kinds([p]).pop()[0] in special or kinds([p]).pop()[1] in special] == \
        [p for p in subset if kinds([p]).pop()[0] in special or kinds([p]).pop()[1] in special]
    outcomes = []
    for numpy in (True, False):
        try:
            outcomes.append(jax.tree.map(np.asarray, _put(m, numpy)))
        except NotImplementedError as e:  # a pair of types MJX cannot collide: the same one named
            outcomes.append(str(e))
    if isinstance(outcomes[0], str) or isinstance(outcomes[1], str):
        assert outcomes[0] == outcomes[1]
    else:
        _assert_same_tree(*outcomes)


def test_put_model_and_make_data_are_unchanged(template_model):
    """put_model with `validation_pairs` and make_data with the numpy groups give MJX's own
    Model and Data (every leaf, and the structure)."""
    ours_model = _put(template_model, True)
    theirs_model = mjx.put_model(template_model)
    _assert_same_tree(ours_model, theirs_model)
    with cp.numpy_collision_pairs():
        ours_data = mjx.make_data(theirs_model)
    assert collision_driver.geom_pairs is cp._MJX_GEOM_PAIRS  # the switch is put back
    _assert_same_tree(ours_data, mjx.make_data(theirs_model))


def _put(m, numpy):
    with cp.numpy_collision_pairs(put_model=numpy):
        return mjx.put_model(m)


def _assert_same_tree(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_switch_nests_and_puts_mjxs_own_back():
    """Catches a block that, nested in another (put_model inside a trace), leaves the other
    block with put_model's subset, or leaves the numpy versions in after the outer block."""
    with cp.numpy_collision_pairs():
        with cp.numpy_collision_pairs(put_model=True):
            assert collision_driver.geom_pairs is cp.validation_pairs
        assert collision_driver.geom_pairs is cp.geom_pairs and collision_driver._geom_groups is cp.geom_groups
    assert collision_driver.geom_pairs is cp._MJX_GEOM_PAIRS and collision_driver._geom_groups is cp._MJX_GEOM_GROUPS
