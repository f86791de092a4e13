"""`--backend auto` and `--backend hybrid`: decided by what this machine measures (issue 20),
not by a table measured on another one."""

import dataclasses
import functools
import json
import time

import pytest

from mjxevo import run
from mjxevo.sim import BACKENDS, NO_GPU_REASON, resolve_backend
from mjxevo.sim import calibrate as cal

# Seconds per step at 30-s evaluations, in the shape `calibrate.measure` returns them, from
# issue 20's H200 figures: Warp (padded hills) 3.6 s at 150 bodies and 6.0 s at 900 (a step
# costs about the same whatever its batch); MuJoCo C 10.3 s for 900 bodies on 16 cores.
H200 = {"mujoco": {"s_per_body": 10.3 * 16 / 900}, "warp": {"a": 3.12, "b": (5.98 - 3.6) / 750}}


def _no_sample():
    raise AssertionError("made the run's bodies for a calibration it does not need")


def test_without_a_gpu_auto_is_mujoco_c_at_once(monkeypatch):
    """Catches `auto` timing MuJoCo Warp or MJX on a CPU device (10-50x slower per step than
    MuJoCo C there), or building the run's bodies for a measurement it does not make."""
    monkeypatch.setattr("mjxevo.sim.calibrate.accelerator_present", lambda: False)
    t0 = time.perf_counter()
    d = cal.decide("auto", _no_sample)
    assert (d.backend, d.gpu_share, d.reason) == ("mujoco", None, NO_GPU_REASON)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("batch, expected", [(10, "mujoco"), (150, "mujoco"), (300, "mujoco"), (900, "hybrid")])
def test_the_choice_weighs_the_measured_rates_at_the_run_s_batch(batch, expected):
    """With the H200's figures: MuJoCo C alone at 10-300 bodies (the GPU's latency per step,
    ~3.1 s of its 3.6-6.0 s, leaves a split less than the margin to gain), both at once at
    900 (the full stream: the model's split, which `measure` then times as hybrid steps
    before it is kept, `test_a_latency_bound_gpu_runs_alone`); with a GPU 10x faster, Warp
    alone.  A split only where it beats the faster alone by the margin, its two sides
    balanced; `--backend hybrid` a share of 0 or 1 where a split does not pay.

    Catches a fixed threshold that ignores the batch, the measurement read the wrong way
    round (the slower backend picked), a split chosen where it does not pay, and a split
    that ignores how many C workers there are."""
    d, p = cal.choose(H200, "warp", batch, 16, 15, "auto")
    s = p["predicted_s"]
    assert d.backend == expected, (d, s)
    assert s[d.backend] <= min(s["mujoco"], s["warp"])  # what is chosen is predicted no slower than either alone
    if expected == "hybrid":
        assert 0 < d.gpu_share < 1 and s["hybrid"] <= (1 - cal.HYBRID_MARGIN) * min(s["mujoco"], s["warp"])
        balanced = cal.t_gpu(H200, "warp", d.gpu_share * batch), cal.t_cpu(H200, (1 - d.gpu_share) * batch, 15)
        assert abs(balanced[0] - balanced[1]) / max(balanced) < 0.05  # both sides end together
        with_16 = cal.choose(H200, "warp", batch, 16, 16, "auto")[0]
        assert with_16.gpu_share < d.gpu_share  # one C worker more takes bodies off the GPU
    asked = cal.choose(H200, "warp", batch, 16, 15, "hybrid")[0]  # --backend hybrid: a share of 0 or 1 where a split does not pay
    assert asked.backend == "hybrid" and asked.gpu_share == {"mujoco": 0.0, "warp": 1.0, "hybrid": d.gpu_share}[expected]
    fast_gpu = {"mujoco": H200["mujoco"], "warp": {"a": 0.3, "b": H200["warp"]["b"] / 10}}
    assert cal.choose(fast_gpu, "warp", batch, 16, 15, "auto")[0].backend == ("mujoco" if batch == 10 else "warp")


def test_a_calibration_of_this_machine_is_short_cached_and_picks_mujoco_c(tmp_path, monkeypatch):
    """`--backend hybrid` on this CPU machine (MuJoCo Warp's CPU device and MuJoCo C, timed on
    a run's own bodies): at most 30 s, every body on MuJoCo C (Warp's CPU device is slower
    per body than a C worker), the figures written to the output folder; the same decision
    again reads the cache (nothing measured), another machine measures again.

    Catches a calibration that takes minutes (e.g. rollouts of the run's full 30 s), one that
    picks Warp's CPU device, a cache that is ignored, and one that is not keyed by the
    machine."""
    pytest.importorskip("warp")
    cfg = run.RunConfig(backend="hybrid", generations=1)  # 30-s evaluations
    cfg = dataclasses.replace(cfg, evolve=dataclasses.replace(cfg.evolve, population=4, offspring=2))
    configs = [cfg, dataclasses.replace(cfg, seed=1)]

    def sample():
        return run.calibration_sample(configs, 4, [2, 2])

    t0 = time.perf_counter()
    d = cal.decide("hybrid", sample, cache_dir=tmp_path, log=lambda msg: None)
    seconds = time.perf_counter() - t0
    assert seconds <= 30, seconds
    assert (d.backend, d.gpu_share) == ("hybrid", 0.0), d.reason
    assert "every body on MuJoCo C" in d.reason and "calibrated in" in d.reason
    entry = cal._read(tmp_path / cal.CALIBRATION_FILE)["entries"][0]
    assert entry["machine"]["cores"] >= 1 and entry["measured"]["warp"]["device"] == "cpu" and entry["measured"]["mujoco"]["s_per_body"] > 0
    monkeypatch.setattr(cal, "measure", lambda *a, **k: pytest.fail("measured again despite the cache"))
    again = cal.decide("hybrid", sample, cache_dir=tmp_path)
    assert (again.backend, again.gpu_share) == (d.backend, d.gpu_share) and "cached in" in again.reason
    monkeypatch.setattr(cal, "machine", lambda: {"host": "elsewhere", "cores": 64, "cpu": "other", "accelerator": ["H200"]})
    monkeypatch.setattr(cal, "measure", lambda *a, **k: {"mujoco": {"s_per_body": 1.0}, "warp": {"a": 0.0, "b": 0.5}})
    assert 0 < cal.decide("hybrid", sample, cache_dir=tmp_path, log=lambda msg: None).gpu_share < 1  # measured again, there a split


def test_what_is_given_or_stored_is_never_measured():
    """A named backend, a given gpu_share and a decision stored with the run pass through
    (a resumed run keeps its split); catches a run re-measured on resume."""
    assert cal.decide("warp", _no_sample) == cal.Decision("warp")
    assert cal.decide("hybrid", _no_sample, gpu_share=0.25).gpu_share == 0.25
    stored = cal.decide("auto", _no_sample, stored=cal.Decision("hybrid", 0.4))
    assert (stored.backend, stored.gpu_share) == ("hybrid", 0.4) and "stored" in stored.reason
    assert "hybrid" in BACKENDS and resolve_backend("warp", 10) == ("warp", None)
    with pytest.raises(ValueError, match="allowed auto, mjx, warp, mujoco, hybrid"):
        resolve_backend("cuda")


def test_gpu_share_only_with_the_hybrid_backend(tmp_path, capsys):
    assert run.main(["--backend", "mujoco", "--gpu-share", "0.5", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--gpu-share 0.5: only with backend hybrid" in err[0]
    assert run.main(["--backend", "hybrid", "--gpu-share", "1.5", "--out", str(tmp_path / "y")]) == 2
    assert "allowed [0, 1]" in capsys.readouterr().err


# ---- the hybrid step timed, on a stand-in machine (issue 29) ----------------------------------------------
#
# A stand-in 16-core GPU machine: its backends cost what a step of theirs costs on the machine
# described, charged to a fake clock (no rollout runs, nothing is timed for real).  Costs are
# seconds per step at the run's 30-s evaluations; the calibration's shorter rollouts cost
# their share of that.  `beside`: how much slower each side of a hybrid step runs while the
# other runs (the GPU's host thread sharing the cores with the C workers, the C share
# sharing them with the GPU's launches); a model of each backend alone does not see it.

CORES = 16


class _Machine:
    def __init__(self, gpu, c_per_body, beside=(1.0, 1.0)):
        self.gpu, self.c_per_body, self.beside = gpu, c_per_body, beside  # gpu(k) s; C s per body per worker
        self.clock = 0.0
        self.built = []  # (name, batch, workers, gpu_share, handle_sizes) of every backend the calibration made

    def c(self, k, workers):
        return self.c_per_body * max(k, workers) / workers if k else 0.0


class _Handle:
    def __init__(self, n, n_gpu):
        self.n, self.n_gpu = n, n_gpu

    def __len__(self):
        return self.n


class _Backend:
    """MuJoCo C (share 0), the GPU (share 1) or the hybrid between, on the stand-in machine."""

    def __init__(self, m: _Machine, settings, workers, share):
        self.m, self.workers, self.share = m, workers, share
        self.per_run = settings.control.control_steps / 600  # 600 control steps: the run's 30 s

    def prepare(self, bodies, context=(), terrain=None):
        from mjxevo.sim.backends.hybrid import gpu_count

        return _Handle(len(bodies), gpu_count(bodies, self.share))

    def evaluate_many(self, requests):
        import numpy as np

        gpu = sum(h.n_gpu for h, _ in requests)
        c = sum(h.n - h.n_gpu for h, _ in requests)
        t_gpu = self.m.gpu(gpu) * (self.m.beside[0] if c else 1.0) if gpu else 0.0
        t_c = self.m.c(c, self.workers) * (self.m.beside[1] if gpu else 1.0)
        self.m.clock += max(t_gpu, t_c) * self.per_run
        return [(np.zeros(len(h)), np.zeros(len(h), dtype=bool)) for h, _ in requests]

    def close(self):
        pass


@pytest.fixture
def stand_in(monkeypatch):
    """Install a stand-in machine (`_Machine`) under the calibration: ``stand_in(machine)``."""
    import os

    def install(m: _Machine):
        monkeypatch.setattr(cal.time, "perf_counter", lambda: m.clock)
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(CORES)))
        monkeypatch.setattr(cal, "accelerator_present", lambda: True)
        monkeypatch.setattr(cal, "warp_installed", lambda: True)
        monkeypatch.setattr(cal, "_on_cpu_device", lambda gpu: False)

        def mujoco(settings, batch, workers=None, processes=False):
            m.built.append(("mujoco", batch, workers, 0.0, None))
            return _Backend(m, settings, workers, 0.0)

        def make(name, settings, batch, workers=None, world=None, gpu_share=None, handle_sizes=None, **_):
            share = {"warp": 1.0, "hybrid": gpu_share}[name]
            m.built.append((name, batch, workers, share, handle_sizes))
            return _Backend(m, settings, workers, share)

        monkeypatch.setattr(cal, "MujocoBackend", mujoco)
        monkeypatch.setattr(cal, "make_backend", make)
        return m

    return install


@functools.lru_cache(maxsize=1)
def _sample900():
    """The paper's stream at its width: 90 runs' handles of 10 bodies, 900 bodies a step."""
    cfg = run.RunConfig(backend="hybrid", terrain=cal.TerrainConfig("hills"))
    cfg = dataclasses.replace(cfg, evolve=dataclasses.replace(cfg.evolve, population=64))
    return cal.Sample(run.sim_settings(cfg), None, [(cfg.terrain, run.initial_bodies(cfg))], 900, [10] * 90)


def _decide(request, tmp_path=None, workers=None):
    return cal.decide(request, _sample900, cache_dir=tmp_path, workers=workers, log=lambda msg: None)


# The H200's figures (issue 29): Warp alone 7.34 s a step of 900 hills bodies and ~4.3 s at
# 225 (nearly flat: a + b k), MuJoCo C such that the model's split, 69 % on Warp, is 6.08 s;
# timed, that hybrid step took 8.30 s: each side slower beside the other.
H200_WARP = lambda k: 3.27 + 0.00452 * k  # noqa: E731
H200_C = 6.08 * 15 / 279  # s per body per worker: 279 C bodies on 15 workers in 6.08 s


@pytest.mark.parametrize("gpu, beside", [(lambda k: 7.34, (1.0, 1.0)), (H200_WARP, (1.15, 1.4))], ids=["flat", "h200"])
def test_a_latency_bound_gpu_runs_alone(stand_in, gpu, beside, tmp_path):
    """A GPU whose step costs about the same whatever its batch: `auto` is MuJoCo Warp alone
    and `hybrid` a share of 1.  Flat: no split can be faster than the GPU's latency.  The
    H200's figures: the model predicts a split 17 % faster (6.08 s for 7.34), the timed
    hybrid steps (the model's share and two nearer the GPU, at the stream's batch of 900 in
    its handles of 10, the C share on 15 of the 16 cores) are slower than Warp alone.

    Catches the split kept on the model's prediction (what issue 29 measured: 8.30 s for
    7.34 on the H200), a split without the margin (flat: a share for C ties with the GPU
    alone), and hybrid steps timed at another batch or handles than the stream's."""
    m = stand_in(_Machine(gpu, H200_C, beside))
    d = _decide("auto", tmp_path)
    assert d.backend == "warp", d.reason
    m.built.clear()
    d = _decide("hybrid")
    assert (d.backend, d.gpu_share) == ("hybrid", 1.0), d.reason
    hybrids = [b for b in m.built if b[0] == "hybrid"]
    if beside != (1.0, 1.0):  # the model's split was timed, as the stream would run it
        model = cal.choose(cal.measure(_sample900(), "warp", 15, cpu_workers_alone=16), "warp", 900, 16, 15, "hybrid")
        assert model[1]["best_share"] == pytest.approx(0.69, abs=0.02) and model[1]["measured_s"]["hybrid"] > 7.34
        assert len(hybrids) == cal.SPLIT_CANDIDATES and hybrids[0][3] == model[1]["best_share"]
        assert all(b[1:3] == (900, 15) and b[4] == [10] * 90 for b in hybrids), hybrids
        assert "timed: the hybrid step" in d.reason
    entry = cal._read(tmp_path / cal.CALIBRATION_FILE)["entries"][0]
    assert entry["version"] == cal.CALIBRATION_VERSION and entry["decision"]["backend"] == "warp"


@pytest.mark.parametrize("gpu, c_per_body, beside", [(lambda k: 20.0, 5.0 * 16 / 900, (1.0, 1.0)),
                                                     (lambda k: 12.0 * k / 900, 8.0 * 16 / 900, (1.3, 1.5))], ids=["slow-gpu", "fast-c"])
def test_fast_mujoco_c_and_a_slow_gpu_is_mujoco_c(stand_in, gpu, c_per_body, beside):
    """MuJoCo C much faster per step than the GPU: `auto` is MuJoCo C, `hybrid` a share of
    0.  Slow GPU: 20 s a step against 5 s on C.  Fast C: Warp 12 s, C 8 s on 16 cores; the
    model's split (5 s) timed beside each other is slower than C alone, though faster
    than Warp alone.

    Catches a calibration that always runs Warp alone on a GPU machine (the fix for
    issue 29 overdone), and a timed hybrid step weighed against Warp alone only."""
    stand_in(_Machine(gpu, c_per_body, beside))
    assert _decide("auto").backend == "mujoco"
    d = _decide("hybrid")
    assert (d.backend, d.gpu_share) == ("hybrid", 0.0), d.reason


def test_a_split_that_pays_when_timed_is_kept(stand_in, tmp_path):
    """Warp and MuJoCo C about as fast as each other (10 s a step of 900 each, Warp's cost
    growing with the batch), each side as fast beside the other as alone: the timed hybrid
    step (about half on each) is about twice as fast, and kept for `auto` and `hybrid`.
    A cached decision of version 1 (the model's word alone) is measured again.

    Catches a calibration that never splits (always the faster alone, or share 1 on a GPU
    machine), and a cache that serves a decision of another version."""
    m = stand_in(_Machine(lambda k: 10.0 * k / 900, 10.0 * 16 / 900))
    d = _decide("auto", tmp_path)
    assert d.backend == "hybrid" and 0.4 < d.gpu_share < 0.6, d.reason
    assert _decide("hybrid").gpu_share == d.gpu_share
    path = tmp_path / cal.CALIBRATION_FILE
    data = cal._read(path)
    data["entries"][0]["version"] = 1
    path.write_text(json.dumps(data))
    m.built.clear()
    again = _decide("auto", tmp_path)
    assert m.built and "calibrated in" in again.reason  # measured again, not read from the version-1 entry
    assert len(cal._read(path)["entries"]) == 2


def test_the_c_share_leaves_the_gpu_a_core(stand_in, monkeypatch):
    """`--workers 16` on 16 cores: the hybrid's C share gets 15 processes (calibrated and run
    with them: `HybridBackend`'s pool), MuJoCo C alone all 16.  Catches a C pool sized by
    --workers alone, which leaves the GPU's host thread no core."""
    from mjxevo.sim.backends.hybrid import hybrid_cpu_workers

    m = stand_in(_Machine(lambda k: 10.0 * k / 900, 10.0 * 16 / 900))
    assert (hybrid_cpu_workers(16), hybrid_cpu_workers(None), hybrid_cpu_workers(4)) == (15, 15, 4)
    d = _decide("hybrid", workers=16)
    assert 0 < d.gpu_share < 1
    assert {b[2] for b in m.built if b[0] in ("mujoco", "hybrid")} == {15}, m.built
    import mjxevo.sim.backends.hybrid as hybrid

    pools = []
    monkeypatch.setattr(hybrid, "WarpBackend", lambda *a, **k: None)
    monkeypatch.setattr(hybrid, "MujocoBackend", lambda s, b, workers, processes: pools.append(workers) or _Pooled())
    hybrid.HybridBackend(_sample900().settings, 900, 0.5, workers=16)
    hybrid.HybridBackend(_sample900().settings, 900, 0.0, workers=16)  # every body on C: no GPU to leave a core for
    assert pools == [15, 16]


class _Pooled:
    pool = type("Pool", (), {"_ensure": lambda self: None})()


def test_the_hybrids_gpu_share_runs_the_largest_step_in_one_rollout(monkeypatch):
    """The stream's largest step (generation 0: 13,500 rows for paper.toml) reaches the
    hybrid's GPU backend as its own largest step, scaled by the share (each of its 1,350
    requests, chunks of 10, rounding up by less than a body).  Catches the hybrid building
    its GPU backend for the steady width only (its generation 0 then ran as sequential
    rollouts, where Warp alone ran one)."""
    import mjxevo.sim.backends.hybrid as hybrid

    built = []
    monkeypatch.setattr(hybrid, "WarpBackend", lambda s, capacity, **k: built.append((capacity, k["largest_step"])))
    monkeypatch.setattr(hybrid, "MujocoBackend", lambda s, b, workers, processes: _Pooled())
    hybrid.HybridBackend(_sample900().settings, 900, 1.0, workers=16, handle_sizes=[10] * 90, largest_step=13500)
    hybrid.HybridBackend(_sample900().settings, 900, 0.5, workers=16, handle_sizes=[10] * 90, largest_step=13500)
    hybrid.HybridBackend(_sample900().settings, 900, 0.5, workers=16, handle_sizes=[10] * 90)
    assert built == [(900, 13500), (450, 6750 + 1350), (450, None)]


def test_gpu_determinism_asks_xla_for_deterministic_learners_before_jax_starts():
    """A run with gpu_determinism "on" (or "all") sets XLA's deterministic GPU ops before JAX
    starts its backends, so the learners' reductions repeat on a GPU; "off" leaves XLA_FLAGS as
    the user set them.  In a fresh interpreter (JAX not started), through `build_backends`'s
    first call.  Catches the flag never set, set for "off", or set after JAX started (where XLA
    no longer reads it: the call then warns)."""
    import os
    import subprocess
    import sys

    script = (
        "import os, warnings\n"
        "from mjxevo.run.config import RunConfig\n"
        "from mjxevo.run.backends import deterministic_learners\n"
        "import sys\n"
        "deterministic_learners([RunConfig(backend='mujoco', gpu_determinism=sys.argv[1])])\n"
        "print(os.environ.get('XLA_FLAGS', ''))\n"
        "import jax; jax.devices()\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    os.environ.pop('XLA_FLAGS', None)\n"
        "    deterministic_learners([RunConfig(backend='mujoco', gpu_determinism='on')])\n"
        "print(len(w), os.environ.get('XLA_FLAGS', ''))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"XLA_FLAGS": "--xla_cpu_max_isa=AVX2"}
    out = {}
    for setting in ("on", "off"):
        r = subprocess.run([sys.executable, "-c", script, setting], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        out[setting] = r.stdout.splitlines()
    assert out["on"][0] == "--xla_cpu_max_isa=AVX2 --xla_gpu_deterministic_ops=true"
    assert out["off"][0] == "--xla_cpu_max_isa=AVX2"
    assert out["on"][1].strip() == "1" and out["off"][1].strip() == "1"  # JAX started: one warning, the flag not set
