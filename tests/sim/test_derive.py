"""What mj_setConst derives, derived for an MJX batch on its device (mjxevo.sim.templates.derive).

With ``derive_on_device`` (a GPU's default) the MJX backend's host writes a body's values
only, and `Derivation` computes the rest for every world of the batch.  Every leaf of such a
batch must equal the compiler's (MJCF through MuJoCo's compiler and mj_setConst, the oracle)
to float32 tolerance, for random bodies on flat ground and on box hills in one batch (the
flat worlds carry the ridges parked: each world its own terrain's statistics).
"""

import jax
import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset
from mjxevo.sim.templates import writer as W
from mjxevo.sim.templates.derive import DERIVED_LEAVES
from mjxevo.sim.backends.mjx_backend import MjxSimulator

BODY = BodyConfig()
HILLS, FLAT = TerrainConfig(name="hills"), TerrainConfig(name="flat")
N = 12  # bodies per terrain
# float32 on both sides; measured <= 1.2e-6 relative (body_invweight0, through inv(M)) and
# <= 5e-7 m absolute (light_poscom0, near zero).
RTOL, ATOL = 2e-5, 2e-6


@pytest.fixture(scope="module")
def batches():
    rng = np.random.default_rng(3)
    bodies = [random_body(rng, int(rng.integers(2, 26)), int(rng.integers(1, 5)), geometry=BODY.geometry) for _ in range(2 * N)]
    sim = MjxSimulator(BODY, HILLS, physics_preset("euler"), ControlConfig(), FitnessConfig(), 2 * N, world=HILLS, derive_on_device=True)
    assert not sim.fit(bodies, bodies)
    sim.host_batch(bodies[:1])  # the template's MJX reference (one body written through mj_setConst, once)
    terrains = [FLAT, HILLS]
    calls = []
    real = W.mujoco.mj_setConst
    W.mujoco.mj_setConst = lambda m, d: calls.append(1)
    try:
        written = [sim.host_batch(bodies[k * N : (k + 1) * N], t) for k, t in enumerate(terrains)]
    finally:
        W.mujoco.mj_setConst = real
    assert calls == []  # the host derived nothing
    derived = sim.device_batch(written, 2 * N)
    # The oracle: each body compiled through MJCF, derived by MuJoCo, sent as it is.
    compiled = [sim.host_batch(bodies[k * N : (k + 1) * N], t, compiled=True) for k, t in enumerate(terrains)]
    sim.derive_on_device = False
    oracle = sim.device_batch(compiled, 2 * N)
    sent = sim.device_batch(written, 2 * N)  # what the host sent, before the device derived
    # The same worlds in the other order: a world's leaves never depend on its batch.
    sim.derive_on_device = True
    swapped = sim.device_batch(written[::-1], 2 * N)
    return derived, oracle, sent, swapped


def _leaves(batch):
    paths, _ = jax.tree_util.tree_flatten_with_path(batch.model)
    return {jax.tree_util.keystr(p): np.asarray(leaf) for p, leaf in paths}


def test_every_leaf_equals_the_compilers(batches):
    """Catches a derivation that gets any quantity wrong, on either terrain, and a writer
    or device path that loses a written value."""
    derived, oracle, _, _ = batches
    ours, theirs = _leaves(derived), _leaves(oracle)
    assert ours.keys() == theirs.keys()
    bad = {k: float(np.abs(ours[k] - theirs[k]).max()) for k in ours
           if not np.allclose(ours[k], theirs[k], rtol=RTOL, atol=ATOL)}
    assert bad == {}


def test_every_derived_leaf_is_derived(batches):
    """The host's rows hold the template's values of what the device derives; every such leaf
    differs from the compiler's for some body, so a derivation that left any of them stale
    (passed it through) would fail `test_every_leaf_equals_the_compilers`.  (But the
    statistics' centre and extent: the terrain's geoms bound them, the bodies lie inside.)"""
    _, oracle, sent, _ = batches
    sent, theirs = _leaves(sent), _leaves(oracle)
    stale = {k.split(".")[-1] for k in theirs
             if not np.allclose(sent[k], theirs[k], rtol=RTOL, atol=ATOL)}
    leaves = {name for name in DERIVED_LEAVES if name != "stat"} | {"meaninertia", "meanmass", "meansize"}
    assert leaves <= stale


def test_a_world_does_not_depend_on_its_batch(batches):
    """Catches a derivation that mixes worlds (reads another world's values or terrain)."""
    derived, _, _, swapped = batches
    a, b = _leaves(derived), _leaves(swapped)
    for k in a:
        if a[k].ndim and a[k].shape[0] == 2 * N:
            np.testing.assert_array_equal(a[k], np.concatenate([b[k][N:], b[k][:N]]), err_msg=k)
