"""`--backend auto` and `--backend hybrid`: decided by what this machine measures (issue 20),
not by a table measured on another one."""

import dataclasses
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
    monkeypatch.setattr("mjxevo.sim.accelerator_present", lambda: False)
    t0 = time.perf_counter()
    d = cal.decide("auto", _no_sample)
    assert (d.backend, d.gpu_share, d.reason) == ("mujoco", None, NO_GPU_REASON)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("batch, expected", [(10, "mujoco"), (150, "mujoco"), (300, "mujoco"), (900, "hybrid")])
def test_the_choice_weighs_the_measured_rates_at_the_run_s_batch(batch, expected):
    """With the H200's figures: MuJoCo C alone at 10-300 bodies (the GPU's latency per step,
    ~3.1 s of its 3.6-6.0 s, leaves a split less than the margin to gain), both at once at
    900 (the full stream); with a GPU 10x faster, Warp alone.  A split only where it beats
    the faster alone by the margin, its two sides balanced; `--backend hybrid` a share of 0
    or 1 where a split does not pay.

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
