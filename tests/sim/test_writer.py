"""The template writer against MuJoCo's compiler, its oracle (mjxevo.sim.templates.writer).

Every per-world field that MuJoCo Warp reads and every per-body MJX leaf, of 200 random
bodies on flat ground and on box hills (one template world: the flat worlds carry the
ridges parked), written by the writer and compiled through MJCF, must agree to float32
tolerance; and of the whole MjModel only the compiler's bounding-volume hierarchy (which
neither backend reads) may differ.  A writer that leaves any field stale fails these tests:
`test_a_stale_field_is_caught` leaves each kind of write out in turn.
"""

import copy

import mujoco
import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.body.genotype import HINGE, Module
from mjxevo.body.layout import cached_layout, layout
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset
from mjxevo.sim.templates import writer as W
from mjxevo.sim.backends.mjx_backend import MjxSimulator

BODY = BodyConfig()
HILLS = TerrainConfig(name="hills")
FLAT = TerrainConfig(name="flat")
RTOL, ATOL = 1e-5, 1e-6  # float32: what both backends hold


def _bodies(n: int, seed: int, sizes=(2, 26)):
    rng = np.random.default_rng(seed)
    return [random_body(rng, int(rng.integers(*sizes)), int(rng.integers(1, 5)), geometry=BODY.geometry) for _ in range(n)]


@pytest.fixture(scope="module")
def mjx_sim():
    sim = MjxSimulator(BODY, HILLS, physics_preset("euler"), ControlConfig(), FitnessConfig(), 8, world=HILLS)
    bodies = _bodies(200, 0)
    assert not sim.fit(bodies, bodies)
    sim.host_batch(bodies[:1])  # the template's MJX reference
    return sim, bodies


@pytest.fixture(scope="module")
def warp_sim(mjx_sim):
    pytest.importorskip("warp")
    from mjxevo.sim.backends.warp_backend import WarpSimulator

    sim = WarpSimulator(BODY, HILLS, physics_preset("euler"), ControlConfig(), FitnessConfig(), 8, world=HILLS, device="cpu")
    sim.template, sim._tight, sim.template_growths = mjx_sim[0].template, mjx_sim[0]._tight, 1
    sim.host_batch(mjx_sim[1][:1])
    return sim


def _differences(sim, bodies, terrain, fields) -> dict[str, int]:
    """{field: bodies whose written rows differ from the compiler's}."""
    (written, ctrl_w), (compiled, ctrl_c) = (sim.body_rows(bodies, terrain, fields, compiled=c) for c in (False, True))
    for a, b in zip(ctrl_w, ctrl_c):
        np.testing.assert_array_equal(a, b)  # set slots, live hinges, neighbours
    out = {}
    for f in fields:
        ok = np.isclose(written[f.key], compiled[f.key], rtol=RTOL, atol=ATOL).reshape(len(bodies), -1).all(1)
        if not ok.all():
            out[f.key] = int((~ok).sum())
    return out


@pytest.mark.parametrize("terrain", [HILLS, FLAT], ids=["hills", "flat"])
def test_written_rows_equal_the_compilers_for_both_backends(mjx_sim, warp_sim, terrain):
    sim, bodies = mjx_sim
    assert _differences(sim, bodies, terrain, sim._row_fields) == {}
    assert _differences(warp_sim, bodies, terrain, warp_sim._layouts[warp_sim.template].row_fields) == {}


def test_the_written_model_is_the_compiled_one_but_its_bvh(mjx_sim):
    """All numeric fields of the MjModel, not only what the backends read: the writer leaves
    nothing of the previous body behind (bodies written one after another)."""
    sim, bodies = mjx_sim
    differing = set()
    for terrain in (HILLS, FLAT):
        for b in bodies[:12]:
            written = sim.written_model(b, terrain)[0]
            mine = {f: np.array(getattr(written, f)) for f in dir(written) if isinstance(getattr(written, f, None), np.ndarray)}
            compiled = sim.compiled_model(b, terrain)[0]
            for f, a in mine.items():
                c = np.array(getattr(compiled, f))
                if a.shape != c.shape or not np.allclose(a, c, rtol=RTOL, atol=ATOL):
                    differing.add(f)
            for s in ("meaninertia", "meanmass", "meansize", "extent"):
                assert np.isclose(getattr(written.stat, s), getattr(compiled.stat, s), rtol=RTOL), s
            np.testing.assert_allclose(written.stat.center, compiled.stat.center, rtol=RTOL, atol=ATOL)
    assert differing <= {"bvh_aabb", "bvh_nodeid"}, differing  # per-body BVH: MuJoCo C's midphase only


@pytest.mark.parametrize("left_out", list(W.WRITTEN_FIELDS) + ["setConst", "statistics"])
def test_a_stale_field_is_caught(mjx_sim, warp_sim, monkeypatch, left_out):
    """Leave one write out (or mj_setConst, or the statistics after it): the comparison of
    the previous tests must report it (it holds the previous body's values) in what one of
    the backends reads (geom_aabb: MuJoCo Warp only; stat: MJX only)."""
    sim, bodies = mjx_sim
    if left_out == "setConst":
        monkeypatch.setattr(W.mujoco, "mj_setConst", lambda m, d: None)
    elif left_out == "statistics":
        monkeypatch.setattr(W._Model, "set_statistics", lambda self, values, i: None)
    else:
        monkeypatch.setattr(W.TemplateWriter, "_plan", staticmethod(lambda plan: [p for p in plan if p[0] != left_out]))
    diff = _differences(sim, bodies[:20], HILLS, sim._row_fields)
    diff.update(_differences(warp_sim, bodies[:20], HILLS, warp_sim._layouts[warp_sim.template].row_fields))
    # rgba marks the parked geoms, which both backends switch off through their margins.
    expected = {"setConst": "body_invweight0", "statistics": "stat.meaninertia", "geom_rgba": "geom_margin"}.get(left_out, left_out)
    assert expected in diff, diff


def test_a_grown_template_rewrites_rows_from_the_kept_layouts():
    """A template growth: every body is written into the new template from its kept arrays
    (no layout recomputed), and the rows still equal the compiler's."""
    sim = MjxSimulator(BODY, FLAT, physics_preset("euler"), ControlConfig(), FitnessConfig(), 8, max_templates=4)
    small, large = _bodies(20, 1, (2, 6)), _bodies(20, 2, (20, 30))
    sim.fit(small)
    sim.host_batch(small)
    first = sim.template
    assert sim.fit(large) == [] and sim.template != first
    sim.host_batch(small[:1])  # the MJX reference of the new template
    import mjxevo.sim.templates.body_arrays as arrays_module

    def recomputed(*args):
        raise AssertionError("a body's template arrays were computed again")

    real = arrays_module._arrays_many
    arrays_module._arrays_many = recomputed
    try:
        assert _differences(sim, small + large, FLAT, sim._row_fields) == {}
    finally:
        arrays_module._arrays_many = real


def test_kept_layouts_follow_an_edited_body():
    """Body.derive: a body edited in place (the EA's operators do) gets its new layout, never
    the one kept for its old morphology (which would write the old body into the template);
    a copy shares its original's layout until it is edited, then gets its own."""
    body = _bodies(1, 3, (4, 5))[0]
    before = cached_layout(body, BODY.geometry)
    path, face = body.free_slots()[0]
    body.module_at(path).children[face] = Module(HINGE, 0, 0)
    after = cached_layout(body, BODY.geometry)
    assert after is not before and len(after.clusters) == len(before.clusters) + 1
    fresh = layout(body, BODY.geometry)
    np.testing.assert_allclose([c.pos for c in after.clusters], [c.pos for c in fresh.clusters])
    twin = body.copy()
    assert cached_layout(twin, BODY.geometry) is after
    path, face = twin.free_slots()[0]
    twin.module_at(path).children[face] = Module(HINGE, 0, 0)
    assert len(cached_layout(twin, BODY.geometry).clusters) == len(after.clusters) + 1
    assert cached_layout(body, BODY.geometry) is after  # the original keeps its own


def test_written_model_simulates_like_the_compiled_one(mjx_sim):
    """The written MjModel itself, stepped by MuJoCo C for 1 s, ends where the compiled one does."""
    sim, bodies = mjx_sim
    b = next(b for b in bodies if b.n_hinges >= 3)
    ends = []
    for model in (sim.written_model, sim.compiled_model):
        m = copy.copy(model(b, HILLS)[0])
        d = mujoco.MjData(m)
        d.ctrl[0::2] = 0.5
        for _ in range(200):
            mujoco.mj_step(m, d)
        ends.append(d.qpos[:3].copy())
    np.testing.assert_allclose(ends[0], ends[1], atol=1e-6)
