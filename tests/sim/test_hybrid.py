"""``--backend hybrid`` (issue 20): each handle's bodies split between MuJoCo Warp (its CPU
device here) and MuJoCo C by a stored share, both at once.

Each body's result is exactly what the backend it ran on gives; the split depends on the
handle's bodies and the stored share only; a hybrid study's databases are reproducible:
two runs write the same rows (a killed one resumes to them: tests/study/test_kill_points.py).
"""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("warp")

from mjxevo import study  # noqa: E402
from mjxevo.run import row_backends  # noqa: E402
from mjxevo.body import random_body  # noqa: E402
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset  # noqa: E402
from mjxevo.sim import MujocoBackend, SimSettings, WarpBackend, make_backend  # noqa: E402
from mjxevo.sim.backends.hybrid import gpu_capacity, gpu_count  # noqa: E402
from mjxevo.store import RunDatabase  # noqa: E402

FLAT = TerrainConfig("flat")
HILLS = TerrainConfig("hills", first_ridge=0.3)  # a ridge under the spawn: the terrain matters at once
SETTINGS = SimSettings(BodyConfig(), HILLS, physics_preset("euler"), ControlConfig(duration=0.5), FitnessConfig())

# A tiny hybrid study: flat and hills, budget 1, 2 runs; its split is calibrated (`FIGURES`).
STUDY = """name = "hybrid"
envs = ["flat", "hills"]
budgets = [1]
controllers = [1]
seeds = "0"
generations = 8
population = 4
offspring = 2
duration = 0.5
backend = "hybrid"
workers = 1

[terrain]
first_ridge = 0.3
"""
RUNS = ["flat-b1/c1-s0", "hills-b1/c1-s0"]
# What the calibration "measures" in these tests (instead of timing this shared machine): C
# 1 s per body on its 1 worker, Warp 7/3 s per body per step, so that 30 % of each step's
# bodies go to Warp: a handle of 2 puts floor(0.6 + u) of them there, 0 or 1 by its bodies.
FIGURES = {"mujoco": {"s_per_body": 1.0}, "warp": {"a": 0.0, "b": 7 / 3}}


def _dump(db: Path) -> dict:
    with RunDatabase(db) as d:
        return d.dump_deterministic()


def test_each_body_is_what_its_backend_gives():
    """Two handles (flat, 1 parameter set; hills, 4 sets) in one hybrid step: the first
    `gpu_count` bodies of each equal, bit for bit, an independent MuJoCo Warp backend given
    the same sub-handles, the rest an independent MuJoCo C backend; `evaluate` equals
    `evaluate_many`; `placement` names the backend of each body; the Warp rows are not C's.

    Catches results joined out of order (the C share first, or one request's rows given to
    another), the C share simulated with the GPU share's controller vectors (an offset
    error), a share simulated on the other backend, and a placement that differs from what
    `prepare` did."""
    rng = np.random.default_rng(12)
    flat = [random_body(rng, int(rng.integers(5, 9)), 1) for _ in range(4)]
    hills = [random_body(rng, int(rng.integers(5, 9)), 4) for _ in range(3)]
    xf, xh = rng.random((4, 40)).astype(np.float32), rng.random((3, 40)).astype(np.float32)
    context = flat + hills
    hybrid = make_backend("hybrid", SETTINGS, batch_size=7, workers=1, world=HILLS, gpu_share=0.5, handle_sizes=[4, 3])
    warp = WarpBackend(SETTINGS, hybrid.gpu.batch_size, workers=1, world=HILLS)
    c = MujocoBackend(SETTINGS, 7, workers=1)
    try:
        hf, hh = hybrid.prepare(flat, context, FLAT), hybrid.prepare(hills, context, HILLS)
        kf, kh = hf.n_gpu, hh.n_gpu
        assert kf == gpu_count(flat, 0.5) and kh == gpu_count(hills, 0.5) and 0 < kf < 4 and 0 < kh < 3  # both sides hold bodies
        assert kh == 1 < 3 * 0.5  # premise: this handle's count is floor(share x n + u) = 1, not its ceiling 2
        assert hybrid.placement(flat) == hf.row_backends("warp") == ["warp"] * kf + ["mujoco"] * (4 - kf)
        assert hybrid.placement(hills) == hh.row_backends("warp") == ["warp", "mujoco", "mujoco"]
        got = hybrid.evaluate_many([(hf, xf), (hh, xh)])
        want_gpu = warp.evaluate_many([(warp.prepare(flat[:kf], context, FLAT), xf[:kf]), (warp.prepare(hills[:kh], context, HILLS), xh[:kh])])
        want_cpu = c.evaluate_many([(c.prepare(flat[kf:], terrain=FLAT), xf[kf:]), (c.prepare(hills[kh:], terrain=HILLS), xh[kh:])])
        for (f, bad), (fg, bg), (fc, bc), k in zip(got, want_gpu, want_cpu, (kf, kh)):
            np.testing.assert_array_equal(f, np.concatenate([fg, fc]))
            np.testing.assert_array_equal(bad, np.concatenate([bg, bc]))
            assert len(f) == k + len(fc)
        for (f, bad), (handle, x) in zip(got, [(hf, xf), (hh, xh)]):
            g, bad1 = hybrid.evaluate(handle, x)
            np.testing.assert_array_equal(f, g)
            np.testing.assert_array_equal(bad, bad1)
        on_c = c.evaluate(c.prepare(flat[:kf], terrain=FLAT), xf[:kf])[0]
        assert not np.array_equal(on_c, got[0][0][:kf])  # premise: Warp (float32) and C (float64) rows differ
        assert np.abs(got[1][0]).max() > 0
    finally:
        for b in (hybrid, warp, c):
            b.close()


def test_the_split_depends_on_the_handle_and_the_share_only():
    """`gpu_count` is a function of the handle's bodies and the share: the same on every call
    and in any order of preparation, at most ceil(share x n) (what `gpu_capacity` gives the
    GPU backend), and ``share`` of the bodies on average, not share rounded to 1/n; shares 0
    and 1 make no backend for the other side.

    Catches a split rounded per handle (0.63 of handles of 10 would be 0.6), one drawn from a
    counter or the clock (a resumed run would place bodies elsewhere: other results), and a
    GPU batch too small for a step's share (a second rollout per step)."""
    rng = np.random.default_rng(0)
    handles = [[random_body(rng, int(rng.integers(5, 9)), 1) for _ in range(10)] for _ in range(300)]
    counts = [gpu_count(h, 0.63) for h in handles]
    assert counts == [gpu_count(h, 0.63) for h in reversed(handles)][::-1]
    assert set(counts) == {6, 7} and abs(np.mean(counts) / 10 - 0.63) < 0.02  # rounding per handle: 0.6
    assert gpu_capacity([10] * 300, 0.63) == 7 * 300 >= sum(counts)
    assert gpu_count(handles[0], 0.0) == 0 and gpu_count(handles[0], 1.0) == 10
    only_c = make_backend("hybrid", SETTINGS, batch_size=4, workers=1, gpu_share=0.0)
    try:
        assert only_c.gpu is None and only_c.sim is None and only_c.placement(handles[0]) == ["mujoco"] * 10
        only_c.share = 0.63  # the database's names: a placement per handle of the lockstep path's chunks
        bodies = [b for h in handles[:3] for b in h]
        names = row_backends(only_c, bodies, 10)
        assert names == [n for h in handles[:3] for n in only_c.placement(h)] and names.count("warp") == sum(counts[:3])
    finally:
        only_c.close()


@pytest.fixture(scope="module")
def hybrid_study(tmp_path_factory):
    from mjxevo.sim import calibrate

    root = tmp_path_factory.mktemp("hybrid")
    toml = root / "hybrid.toml"
    toml.write_text(STUDY)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(calibrate, "measure", lambda *a, **k: FIGURES)
        assert study.main([str(toml), "--out", str(root / "a"), "--quiet"]) == 0
        yield root, toml, mp


def test_two_runs_of_a_hybrid_study_write_the_same_databases(hybrid_study):
    """The same hybrid study twice: every table but timing equal, row for row; the split
    calibrated at the start is stored with each run (its config's gpu_share) and the rows
    name the backend each body ran on (both of them).

    Catches a split that depends on timing or on the order of work (e.g. bodies handed to
    whichever side is idle first): a body that moves from Warp to C (or back) gets another
    fitness, so the databases differ."""
    root, toml, _ = hybrid_study
    assert study.main([str(toml), "--out", str(root / "b"), "--quiet"]) == 0
    for name in RUNS:
        a, b = _dump(root / "a" / name / "run.sqlite"), _dump(root / "b" / name / "run.sqlite")
        for table in a:
            assert a[table] == b[table], (name, table)
        with RunDatabase(root / "a" / name / "run.sqlite") as d:
            assert {r["backend"] for r in d._rows("SELECT backend FROM individuals")} == {"warp", "mujoco"}
            assert '"gpu_share": 0.3' in d.get_meta("config")
    assert (root / "a" / "calibration.json").exists()


# A hybrid study killed with SIGKILL at every point that hurts (the calibration, the first
# compile, commits with its runs at different generations, the audit) and resumed to the
# uninterrupted study: tests/study/test_kill_points.py.
