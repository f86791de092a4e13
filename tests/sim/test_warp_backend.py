"""MuJoCo Warp backend on Warp's CPU device (the graphs are captured and replayed there too).

Padded Warp template == MJX-JAX on the same template == MuJoCo C of each unpadded body,
within tolerances that the same bodies with dead actuators fail; each body of a
heterogeneous batch behaves as alone; new bodies of a template neither recompile nor
re-capture; NaN -> 0 + flag; buffer overflows are reported; `--backend warp` end to end.
Physics is converged (50 solver iterations, as in test_mjx_backend) and horizons are short:
the first Warp use in a process compiles its kernels (~30 s here, cached on disk).
"""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("warp")

from mjxevo.body import random_body  # noqa: E402
from mjxevo.body.mjcf import body_to_mjcf  # noqa: E402
from mjxevo.config import ControlConfig, TerrainConfig  # noqa: E402
from mjxevo.control import hinge_genes  # noqa: E402
from mjxevo.sim import SimSettings, WarpBackend  # noqa: E402
from mjxevo.sim.backends.cpu import CpuJob, rollout  # noqa: E402
from mjxevo.sim.backends.warp_backend import WarpSimulator, compile_count, module_loads  # noqa: E402
# The converged physics, 1-s control and terrains of the MJX backend's tests (hills with the
# first ridge under the robots, so that slopes are touched within 1 s).
# The same bodies too, hence the same templates (MJX-JAX's rollout below has the Euler
# physics, so it is a compile of its own: ~40 s per terrain on 2 cores).
from test_mjx_backend import BODY, CONTROL, FIT, N, _bodies, _terrain, c_model  # noqa: E402
from test_mjx_backend import CONVERGED as MJX_CONVERGED  # noqa: E402
from test_mjx_backend import C_TOL as MJX_C_TOL  # noqa: E402  (MJX-JAX vs MuJoCo C)

# The converged physics of the MJX tests, with the Euler integrator.  Under implicitfast,
# MuJoCo C drops the velocity servo's implicit damping while the joint's total actuator
# torque is clamped by actuatorfrcrange (SPEC 1's torque limit); MuJoCo Warp 3.17 drops it
# only for an actuator's own forcerange, so with saturating servos the two part by 2-3 cm
# over 1 s (measured; docs/design.md).  Euler has no actuator derivatives: there they agree.
CONVERGED = dataclasses.replace(MJX_CONVERGED, name="converged-euler", integrator="Euler")

# Stated tolerances (core position, m, max over the 1-s trajectory), measured on these bodies:
# Warp vs MuJoCo C <= 1.9e-4 (flat and hills; Warp float32, C float64, box-box pairs by the
# same primitive); the same bodies with dead actuators part from C by >= 8e-3.
C_TOL = {"flat": 1e-3, "hills": 1e-3}
# Warp vs MJX-JAX on the same padded template: equal while airborne (<= 3e-8 before the first
# contact; dead actuators >= 1.4e-4); with contacts they differ as MJX differs from C (MJX's
# box-plane contact generation, up to 6 cm here), so there only MJX's own C tolerance holds.
AIRBORNE_TOL = 2e-6


import mujoco as _mujoco  # noqa: E402

_REAL_SET_CONST = _mujoco.mj_setConst


def _dead(batch):
    """The same batch with every actuator's gain and bias zeroed (limp joints)."""
    return batch.with_rows(actuator_gainprm=0 * batch.rows["actuator_gainprm"], actuator_biasprm=0 * batch.rows["actuator_biasprm"])


def _c_trajectory(env, body, learned, dead=False):
    xml, model = c_model(env, body, CONVERGED, dead)
    job = CpuJob(xml, hinge_genes(body, learned), body.neighbour_matrix())
    r = rollout(job, CONTROL, FIT, BODY.geometry.joint_range, record=True, model=model)
    return r.trajectory[1:], r.fitness


@pytest.fixture(scope="module", params=["flat", "hills"])
def warp_run(request):
    env = request.param
    bodies, learned = _bodies(3 if env == "flat" else 4)  # as test_mjx_backend's fixture
    sim = WarpSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=N, device="cpu")
    batch = sim.stack(bodies, verify=True)
    fit, bad, traj, contacts = sim.rollout(batch, learned, record=True)
    overflow = sim.last_overflow.copy()
    _, _, traj_dead, _ = sim.rollout(_dead(batch), learned, record=True)
    c = [_c_trajectory(env, b, learned[i]) for i, b in enumerate(bodies)]
    c_dead = [_c_trajectory(env, b, learned[i], dead=True)[0] for i, b in enumerate(bodies)]
    # Bodies whose actuation moves them clearly more than the tolerance: the null test's premise.
    moving = np.array([np.abs(cd - ca).max() > 2 * C_TOL[env] for cd, (ca, _) in zip(c_dead, c)])
    return dict(env=env, sim=sim, bodies=bodies, learned=learned, batch=batch, fit=fit, bad=bad, traj=traj,
                contacts=contacts, overflow=overflow, traj_dead=traj_dead, c=c, moving=moving)


def test_padded_warp_equals_mujoco_c_and_dead_actuators_fail(warp_run):
    """Catches: a controller that does not drive the joints, per-body fields not reaching the
    physics (e.g. actuator gains or masses of body 0 used for all), a wrong fitness."""
    r = warp_run
    env = r["env"]
    assert not r["bad"].any() and not r["overflow"].any()
    assert r["contacts"].max() > 0  # the robots touch the ground (and on hills, the ridge)
    assert r["moving"].sum() >= N // 2, "premise: actuation must move most test bodies"
    for i in range(N):
        c_traj, c_fit = r["c"][i]
        assert np.abs(c_traj - r["traj"][i]).max() < C_TOL[env]
        assert abs(c_fit - r["fit"][i]) < C_TOL[env]
        if r["moving"][i]:  # the null test: dead actuators must fail the same tolerance
            assert np.abs(c_traj - r["traj_dead"][i]).max() > C_TOL[env]


def test_padded_warp_equals_mjx_jax_on_the_same_template(warp_run):
    """Catches: Warp reading the template differently from MJX (per-world rows, masses,
    joint axes, another control law): airborne the two agree to float32 rounding, and the
    dead-actuator run fails that.  With contacts only MJX's own deviation from C is asserted."""
    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    r = warp_run
    env = r["env"]
    jsim = MjxSimulator(BODY, _terrain(env), CONVERGED, CONTROL, FIT, batch_size=N)
    _, jbad, jtraj, jcontacts = jsim.rollout(jsim.stack(r["bodies"]), r["learned"], record=True)
    jtraj, jcontacts = np.asarray(jtraj), np.asarray(jcontacts)
    assert jsim.template == r["sim"].template
    assert not np.asarray(jbad).any()
    for i in range(N):
        touched = (r["contacts"][i] > 0) | (jcontacts[i] > 0)
        airborne = int(np.argmax(touched))  # ticks before the first contact in either
        assert airborne >= 2  # premise: the robots spawn above the ground
        assert np.abs(jtraj[i, :airborne] - r["traj"][i, :airborne]).max() < AIRBORNE_TOL
        assert np.abs(jtraj[i, :airborne] - r["traj_dead"][i, :airborne]).max() > AIRBORNE_TOL
        assert np.abs(jtraj[i] - r["traj"][i]).max() < MJX_C_TOL[env]


def test_each_body_of_a_heterogeneous_batch_behaves_as_alone(warp_run):
    """Each body alone (the reference of its own program: every shared field is its own)
    equals its row of the mixed batch.  Catches a derived field left shared across worlds
    (e.g. geom_aabb, body_invweight0), rows written to the wrong world, worlds that interact."""
    r = warp_run
    for i in (1, 2):  # body 0 is the batch's reference already
        alone = WarpSimulator(BODY, _terrain(r["env"]), CONVERGED, CONTROL, FIT, batch_size=2, device="cpu")
        alone.fit(r["bodies"])
        assert alone.template == r["sim"].template
        f, bad, traj, _ = alone.rollout(alone.stack([r["bodies"][i]]), r["learned"][[i, i]], record=True)
        assert np.abs(traj[0] - r["traj"][i]).max() < 1e-5
        assert abs(f[0] - r["fit"][i]) < 1e-5


def test_new_bodies_of_the_template_neither_recompile_nor_recapture(warp_run):
    """Catches: a program rebuilt (graphs re-captured) or kernels reloaded per batch, and a
    stale program that keeps the previous batch's bodies (results must follow the bodies)."""
    r = warp_run
    sim, bodies, learned = r["sim"], r["bodies"], r["learned"]
    f0, _ = sim.rollout(sim.stack(bodies), learned)  # the production program: built here (or before)
    builds, loads, growths = compile_count(), module_loads(), sim.template_growths
    rng = np.random.default_rng(11)
    fresh = next(b for b in (random_body(rng, int(rng.integers(3, 7)), 4) for _ in range(200)) if sim.fits(b))
    f1, _ = sim.rollout(sim.stack([fresh] + bodies[1:]), learned)
    f2, _ = sim.rollout(sim.stack(bodies[::-1]), learned[::-1])
    assert (compile_count(), module_loads(), sim.template_growths) == (builds, loads, growths)
    assert np.allclose(f2[::-1], f0, atol=1e-6) and np.allclose(f0, r["fit"], atol=1e-6)
    assert np.allclose(f1[1:], f0[1:], atol=1e-6) and abs(f1[0] - f0[0]) > 1e-6


def test_default_programs_sort_contacts_and_rows(warp_run):
    """The default gpu_determinism is "on", and its programs carry MuJoCo Warp's CONTACTS (1) and
    CONSTRAINT (2) flags, not ATOMICS (4, ~10x the cost).  Catches a default of "off", a flag
    missing from or added to the mapping, and a simulator that does not set them."""
    from mjxevo.config import DEFAULT_GPU_DETERMINISM

    sim = warp_run["sim"]
    assert DEFAULT_GPU_DETERMINISM == "on" and sim.determinism == "on"
    assert int(sim.program(sim.template, N).model.opt.deterministic) == 1 | 2


def test_nonfinite_gives_zero_and_flag(warp_run):
    """Catches: NaN controls clamped into range by the actuator (silently finite), NaN fitness."""
    r = warp_run
    sim = r["sim"]
    bad_learned = r["learned"].copy()
    bad_learned[1] = np.nan
    f, bad = sim.rollout(sim.stack(r["bodies"]), bad_learned)
    assert bad[1] and f[1] == 0.0
    assert not bad[[0, 2, 3]].any() and np.allclose(f[[0, 2, 3]], r["fit"][[0, 2, 3]], atol=1e-6)


def test_backend_reports_overflow_evaluates_many_and_falls_back_to_mujoco_c():
    """WarpBackend: evaluate_many == evaluate per request (catches rows of one request read
    from another's worlds); a body that no longer fits the spent template budget runs on
    MuJoCo C (catches dropped bodies); a contact buffer too small warns and is counted
    (catches contacts dropped silently)."""
    rng = np.random.default_rng(3)
    bodies = [random_body(rng, int(rng.integers(5, 11)), 4) for _ in range(6)]
    learned = rng.random((6, 40)).astype(np.float32)
    small = sorted(bodies, key=lambda b: b.n_hinges)
    assert small[-1].n_hinges > small[1].n_hinges  # premise: the last body cannot fit a template of the first two
    settings = SimSettings(BODY, TerrainConfig("flat"), CONVERGED, ControlConfig(duration=0.5), FIT)
    backend = WarpBackend(settings, batch_size=2, max_templates=1, workers=1)
    try:
        a = backend.prepare(small[:2])
        b = backend.prepare([small[1], small[-1]])  # the largest body does not fit the first template
        assert backend.fallback_bodies == 1 and b.on_cpu == [1]
        xa, xb = learned[:2], learned[[1, 3]]  # small[1] with the same controller in both requests
        many = backend.evaluate_many([(a, xa), (b, xb)])
        for (f, bad), (f1, bad1) in zip(many, [backend.evaluate(a, xa), backend.evaluate(b, xb)]):
            assert np.allclose(f, f1, atol=1e-6) and (bad == bad1).all()
        assert abs(many[1][0][0] - many[0][0][1]) < 1e-6
        c_fit = rollout(CpuJob(body_to_mjcf(small[-1], BODY, TerrainConfig("flat"), CONVERGED), hinge_genes(small[-1], xb[1]), small[-1].neighbour_matrix()),
                        settings.control, FIT, BODY.geometry.joint_range).fitness
        assert many[1][0][1] == pytest.approx(c_fit)
        assert backend.overflow_evaluations == 0
    finally:
        backend.close()
    tight = dataclasses.replace(settings, physics=dataclasses.replace(CONVERGED, max_contacts=1))
    cramped = WarpBackend(tight, batch_size=2, workers=1)
    try:
        with pytest.warns(RuntimeWarning, match="max_contacts"):
            cramped.evaluate(cramped.prepare(small[:2]), learned[:2])
        assert cramped.overflow_evaluations == 2
    finally:
        cramped.close()


def test_backend_warp_end_to_end(tmp_path, monkeypatch):
    """`python -m mjxevo.run --backend warp --gpu-determinism off`: a tiny run completes and
    records its backend, its determinism and one compile per template, and every program it
    builds runs without MuJoCo Warp's determinism flags (the default, "on", sets them:
    test_default_programs_sort_contacts_and_rows).  Catches a backend the orchestrator cannot
    drive (interface, resume state, timing), per-generation recompiles, and the setting lost on
    its way from the flag to the programs (the default would reach them) or not stored."""
    import json
    import sqlite3

    from mjxevo.run import main
    from mjxevo.sim.backends import warp_program
    from mjxevo.store import RunDatabase

    flags = []
    build = warp_program.Program._build

    def recording(self, *args):
        flags.append(int(self.model.opt.deterministic))
        return build(self, *args)

    monkeypatch.setattr(warp_program.Program, "_build", recording)
    argv = ["--env", "flat", "--budget", "2", "--generations", "2", "--population", "4", "--offspring", "2",
            "--duration", "0.5", "--workers", "1", "--backend", "warp", "--gpu-determinism", "off", "--quiet", "--out", str(tmp_path)]
    assert main(argv) == 0
    assert flags and set(flags) == {0}
    with RunDatabase(tmp_path / "c1-s0" / "run.sqlite") as db:
        config = json.loads(db.get_meta("config"))
        assert config["backend"] == "warp" and config["gpu_determinism"] == "off"
        stats = db.generation_stats()
        assert [s["generation"] for s in stats] == [0, 1, 2] and stats[-1]["evaluations"] == 2 * (4 + 2 * 2)
    with sqlite3.connect(tmp_path / "c1-s0" / "run.sqlite") as conn:
        compiles = [c for (c,) in conn.execute("SELECT compiles FROM timing ORDER BY generation")]
    assert compiles == [1, 0, 0]  # one template (grown for generation 0 and its look-ahead), no re-capture


def test_what_mj_setconst_derives_is_derived_on_the_device(warp_run, monkeypatch):
    """With ``derive_on_device`` (a GPU's default) the host leaves what mj_setConst derives
    (subtree masses, invweight0, actuator_acc0, geom bounds) to MuJoCo Warp's set_const at
    load: every per-world field of the loaded program equals the compiler's model of each
    body (float32 tolerance), and the host rows never held them.  Catches a load that skips
    set_const (the derived rows stay zero), a set_const that reads another world's values, and
    a host that still runs mj_setConst.  (On Warp's CPU device the host derives them: faster.)"""
    from mjxevo.sim.backends import warp_program
    from mjxevo.sim.templates import writer

    sim, bodies = warp_run["sim"], warp_run["bodies"]
    assert sim.derive_on_device is False  # Warp's CPU device: the host's mj_setConst
    monkeypatch.setattr(sim, "derive_on_device", True)
    calls = []
    monkeypatch.setattr(writer.mujoco, "mj_setConst", lambda m, d: calls.append(1))
    batch = sim.device_batch([sim.host_batch(bodies)], N)
    assert calls == []  # the host derived nothing
    derived = [f for f in batch.rows if f in writer.DERIVED_FIELDS]
    assert {"body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0", "geom_aabb", "geom_rbound"} <= set(derived)
    assert all(not np.asarray(batch.rows[f]).any() for f in derived)
    monkeypatch.setattr(writer.mujoco, "mj_setConst", _REAL_SET_CONST)
    program = warp_program.Program(sim._layouts[sim.template], sim.template.n_hinges, N, sim, record=False)
    program.load([batch])
    compiled = sim.host_batch(bodies, compiled=True)  # the oracle: MJCF through MuJoCo's compiler
    for f in sim._layouts[sim.template].fields:
        on_device = getattr(program.model, f).numpy().reshape(N, -1)[: len(bodies)]
        np.testing.assert_allclose(on_device, np.asarray(compiled.rows[f]).reshape(len(bodies), -1), rtol=1e-5, atol=2e-6, err_msg=f)
    # Without set_const the derived fields are what the host sent: zeros, which the oracle rejects.
    monkeypatch.setattr(warp_program.mjw, "set_const", lambda m, d: None)
    program.loaded = None
    program.load([batch])
    stale = [f for f in derived if not np.allclose(getattr(program.model, f).numpy().reshape(N, -1)[: len(bodies)],
                                                   np.asarray(compiled.rows[f]).reshape(len(bodies), -1), rtol=1e-5, atol=2e-6)]
    assert "body_invweight0" in stale and "body_subtreemass" in stale


def test_warp_honours_noslip_iterations(warp_run):
    """MuJoCo Warp runs MuJoCo's no-slip iterations (`PhysicsConfig.noslip_iterations`, the
    `euler-noslip` candidate of issue 21): with them on, each body's Warp trajectory equals
    MuJoCo C's with them on (measured <= 1.1e-4 m over 1 s), while the fixture's Warp run
    without them misses C's by more than the tolerance on most moving bodies (measured 1e-3 to
    3.6e-2 m).  Catches a Warp (or a template writer) that drops the option: a silent change
    of physics between the GPU and the CPU."""
    r = warp_run
    env = r["env"]
    noslip = dataclasses.replace(CONVERGED, name="converged-noslip", noslip_iterations=10)
    sim = WarpSimulator(BODY, _terrain(env), noslip, CONTROL, FIT, batch_size=N, device="cpu")
    _, bad, traj, _ = sim.rollout(sim.stack(r["bodies"]), r["learned"], record=True)
    assert not bad.any()
    ignored = 0
    for i, b in enumerate(r["bodies"]):
        xml, model = c_model(env, b, noslip, False)
        c = rollout(CpuJob(xml, hinge_genes(b, r["learned"][i]), b.neighbour_matrix()), CONTROL, FIT, BODY.geometry.joint_range,
                    record=True, model=model).trajectory[1:]
        assert np.abs(c - traj[i]).max() < C_TOL[env]
        ignored += np.abs(c - r["traj"][i]).max() > C_TOL[env]  # Warp without no-slip against C with it
    assert ignored >= N // 2, "premise: no-slip must change most trajectories by more than the tolerance"


def test_broadphase_pairs_cut_to_the_batch_leave_the_rollout_as_it_was(warp_run):
    """The NXN pair list cut to the pairs some world of the batch can collide
    (`warp_program.PairList`) gives the rollout of MuJoCo Warp's whole list bit for bit (Warp's
    CPU device tests the pairs in order, and the pairs cut emit nothing), for the batch the
    program was built for, a batch that needs fewer pairs (the list rewritten) and the first
    again.  Catches a cut that drops a pair some world needs (one world's live geoms taken for
    all, the ridges' pairs with the slots of hills bodies dropped, self-collision pairs of two
    live slots dropped) and a list not rewritten for the batch loaded."""
    r = warp_run
    sim, bodies, learned = r["sim"], r["bodies"], r["learned"]
    program = sim.program(r["batch"].template, N, True, r["batch"])
    assert program.pairs is not None and program.pairs.capacity < len(program.pairs.geom_pair)  # premise: the list is cut
    full = WarpSimulator(BODY, _terrain(r["env"]), CONVERGED, CONTROL, FIT, batch_size=N, device="cpu", cut_pairs=False)
    full.fit(bodies)
    assert full.template == sim.template
    f, bad, traj, contacts = full.rollout(full.stack(bodies), learned, record=True)
    assert np.array_equal(traj, r["traj"]) and np.array_equal(contacts, r["contacts"]) and np.array_equal(f, r["fit"])
    assert contacts.max() > 0
    one = [bodies[0]] * N  # one body in every world: fewer pairs can touch
    assert np.count_nonzero(program.pairs.needed(sim.stack(one).rows["geom_margin"])) < np.count_nonzero(program.pairs.needed(r["batch"].rows["geom_margin"]))
    for batch_bodies in (one, bodies):
        cut = sim.rollout(sim.stack(batch_bodies), learned, record=True)
        whole = full.rollout(full.stack(batch_bodies), learned, record=True)
        assert all(np.array_equal(a, b) for a, b in zip(cut, whole))


def test_a_batch_that_needs_more_pairs_than_its_program_holds_gets_a_program_that_holds_them(monkeypatch):
    """A program's pair list holds a batch's pairs with room; a later batch of the template that
    needs more (here: no room, no anticipated bodies) gets the program built again for it, not
    a list that drops its pairs.  Catches `fits` not checked (contacts of the new pairs lost:
    the rollout would differ from the whole list's) and a rebuild that forgets the need."""
    from mjxevo.sim.backends import warp_program

    monkeypatch.setattr(warp_program.PairList, "SLACK", 0.0)
    bodies, learned = _bodies(4)
    sim = WarpSimulator(BODY, _terrain("hills"), CONVERGED, CONTROL, FIT, batch_size=N, device="cpu")
    sim.fit(bodies)
    sim.grown_for = []  # nothing anticipated: the capacity is the first batch's need (+ 32)
    small = min(bodies, key=lambda b: b.n_modules)
    sim.rollout(sim.stack([small] * N), learned)
    program = sim.program(sim.template, N)
    assert sim.pair_rebuilds == 0 and not program.pairs.fits(sim.stack(bodies).rows["geom_margin"])  # premise
    f = sim.rollout(sim.stack(bodies), learned)[0]
    assert sim.pair_rebuilds == 1 and sim.program(sim.template, N).pairs.capacity >= 1.5 * program.pairs.capacity - 1
    full = WarpSimulator(BODY, _terrain("hills"), CONVERGED, CONTROL, FIT, batch_size=N, device="cpu", cut_pairs=False)
    full.fit(bodies)
    assert np.array_equal(f, full.rollout(full.stack(bodies), learned)[0])


def test_pair_list_needs_every_pair_live_together_somewhere_and_writes_them_first():
    """`PairList` on a hand-made list: a pair is needed iff its two geoms are live (margin not
    parked) in one same world; the list written holds the needed pairs first, in the original
    order, then pairs that are not, and every parallel column of the list (MuJoCo Warp 4.2's
    body pair per entry too) follows its geom pair.  Catches live geoms of different worlds
    combined, a needed pair written after the capacity, and a column left in the old order."""
    import warp as wp

    from mjxevo.sim.backends.warp_program import PairList

    geom_pair = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [0, 3]], np.int32)
    model = type("M", (), {})()
    model.nxn_geom_pair_filtered = wp.array(geom_pair, dtype=wp.vec2i, device="cpu")
    model.nxn_pairid_filtered = wp.array(np.full((6, 2), -1, np.int32), dtype=wp.vec2i, device="cpu")
    parked, live = -1000.0, 0.0
    margins = np.array([[live, live, parked, parked], [parked, parked, live, live]], np.float32)  # world 0: 0, 1; world 1: 2, 3
    assert PairList.needed_of(geom_pair, margins).tolist() == [True, False, False, False, True, False]
    pairs = PairList(model, margins)  # 2 pairs needed
    assert pairs.capacity == 6  # 2 + 32 room, at most the whole list
    pairs = PairList(model, margins, anticipated=margins)
    pairs.capacity = 3  # as a bigger list would cut it
    pairs.written = np.arange(6)
    model.nxn_geom_pair_filtered = wp.array(geom_pair[:3], dtype=wp.vec2i, device="cpu")
    model.nxn_pairid_filtered = wp.array(np.full((3, 2), -1, np.int32), dtype=wp.vec2i, device="cpu")
    body_pair = 10 + geom_pair  # a body pair per entry, told apart from the geom pair
    pairs.columns["nxn_geom_pair_body"] = body_pair
    model.nxn_geom_pair_body = wp.array(body_pair[:3], dtype=wp.vec2i, device="cpu")
    pairs.write(margins)
    assert model.nxn_geom_pair_filtered.numpy().tolist() == [[0, 1], [2, 3], [0, 2]]
    assert model.nxn_geom_pair_body.numpy().tolist() == [[10, 11], [12, 13], [10, 12]]
    assert pairs.fits(margins) and not pairs.fits(np.zeros((1, 4), np.float32))  # every geom live: all 6 pairs
    with pytest.raises(ValueError, match="broadphase pairs"):
        pairs.write(np.zeros((1, 4), np.float32))


def test_a_grown_template_compiles_its_kernels_where_its_rows_are_written():
    """A template that grows gets new MuJoCo Warp kernels (some are specialised on nv, njmax):
    they are compiled where the grown template's first rows are written (`WarpSimulator.warm`,
    during a study's prepare, beside a rollout on a GPU), so its first launch loads no kernel
    module; the warm-up is no program (`compile_count`).  Catches the compile left to the first
    launch (the stall of paper.toml's real command at its first growth) and a warm-up counted
    as a compile."""
    rng = np.random.default_rng(5)
    small = [random_body(rng, int(rng.integers(5, 8)), 4) for _ in range(4)]
    big = [random_body(rng, int(rng.integers(14, 20)), 4) for _ in range(4)]
    sim = WarpSimulator(BODY, _terrain("flat"), CONVERGED, CONTROL, FIT, batch_size=4, device="cpu", geom_headroom=0, lookahead_adds=0)
    learned = rng.random((4, 40)).astype(np.float32)
    sim.rollout(sim.stack(small), learned)
    nv_before, compiles, loads = sim._layouts[sim.template].reference.nv, compile_count(), module_loads()
    batch = sim.stack(big)
    assert sim._layouts[sim.template].reference.nv > nv_before  # premise: the template grew its dofs
    assert module_loads() > loads and compile_count() == compiles  # compiled here, no program counted
    loads = module_loads()
    sim.rollout(batch, learned)
    assert module_loads() == loads and compile_count() == compiles + 1


def test_backends_submitted_together_launch_side_by_side_with_the_results_of_each_alone(monkeypatch):
    """`submit_together` of two MuJoCo Warp backends (a stream whose flat runs have a template of
    their own): one `launch_many` of both rollouts, each request's results those of its backend
    alone, bit for bit; the stream counts their device time once (the longest).  Catches a
    joint path that falls back to one launch after the other (the cost it exists to remove:
    6.0-6.3 s against 4.1-4.3 s a step on an H100), that hands one backend's vectors or results
    to the other, or device time summed over rollouts that ran at the same time."""
    from mjxevo.sim.backends.template_backend import submit_together
    from mjxevo.stream import device_time_added

    rng = np.random.default_rng(5)
    bodies = [random_body(rng, int(rng.integers(5, 9)), 4) for _ in range(4)]
    learned = rng.random((4, 40)).astype(np.float32)
    flat = WarpBackend(SimSettings(BODY, TerrainConfig("flat"), CONVERGED, ControlConfig(duration=0.3), FIT), batch_size=2, workers=1)
    hills = WarpBackend(SimSettings(BODY, _terrain("hills"), CONVERGED, ControlConfig(duration=0.3), FIT), batch_size=2, workers=1)
    try:
        a, b = flat.prepare(bodies[:2]), hills.prepare(bodies[2:])
        alone = [flat.submit([(a, learned[:2])]).result(), hills.submit([(b, learned[2:])]).result()]
        calls = []
        many = WarpSimulator.launch_many

        def recording(jobs):
            calls.append(len(jobs))
            return many(jobs)

        monkeypatch.setattr(WarpSimulator, "launch_many", staticmethod(recording))
        subs = submit_together([(flat, [(a, learned[:2])]), (hills, [(b, learned[2:])])])
        together = [s.result() for s in subs]
        assert calls == [2]
        for got, want in zip(together, alone):  # each: [(fitness, nonfinite)] of its one request
            assert np.array_equal(got[0][0], want[0][0]) and np.array_equal(got[0][1], want[0][1])
        assert not np.array_equal(together[0][0][0], together[1][0][0])  # premise: the two backends' results differ
        assert subs[0].joint is subs[1].joint and len(subs[0].joint) == 2
        subs[0].device_seconds, subs[1].device_seconds = 2.0, 3.0
        assert device_time_added(subs[0]) + device_time_added(subs[1]) == 3.0
        subs[0].device_seconds, subs[1].device_seconds = 3.0, 2.0
        assert device_time_added(subs[0]) + device_time_added(subs[1]) == 3.0
    finally:
        flat.close()
        hills.close()
