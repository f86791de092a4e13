"""`--backend auto`: the backend measured fastest for the batch a run will simulate."""

import pytest

from mjxevo.sim import MEASURED_EVALS30_PER_S, choose_backend, resolve_backend

# A made-up crossover table (30-s evaluations/s by batch) so the test does not depend on
# the measured one the lead fills in: warp passes 16 cores of MuJoCo C (8 each) at ~200.
TABLE = {"warp": {10: 10.0, 100: 100.0, 1000: 1000.0}, "mjx": {10: 1.0, 1000: 200.0}}


def test_without_an_accelerator_it_stays_mujoco():
    """Catches: a GPU backend chosen on a CPU-only machine (10-50x slower there)."""
    for batch in (1, 50, 900, 100_000):
        name, why = choose_backend(batch, accelerator=False, cpu_cores=2, warp=True, table=TABLE, mujoco_per_core=8.0)
        assert name == "mujoco" and "no GPU" in why


@pytest.mark.parametrize("batch, cores, expected", [(50, 16, "mujoco"), (300, 16, "warp"), (300, 64, "mujoco"), (5000, 64, "warp")])
def test_with_a_gpu_the_fastest_measured_for_this_batch_and_host(batch, cores, expected):
    """Catches: a fixed threshold that ignores the batch or the host's core count, and a
    table read the wrong way round (the slower backend picked)."""
    name, why = choose_backend(batch, accelerator=True, cpu_cores=cores, warp=True, table=TABLE, mujoco_per_core=8.0)
    assert name == expected
    assert str(batch) in why and f"{cores} cores" in why and len(why.splitlines()) == 1


def test_interpolates_between_measured_batches():
    """Catches: nearest-point lookup (300 would read as 100 -> mujoco at 16 cores x 8 = 128)."""
    assert choose_backend(300, True, 16, True, table=TABLE, mujoco_per_core=8.0)[1].startswith("~300 ")


def test_without_warp_lang_the_next_fastest():
    """Catches: choosing warp where it cannot be imported."""
    name, why = choose_backend(5000, accelerator=True, cpu_cores=16, warp=False, table=TABLE, mujoco_per_core=8.0)
    assert name == "mjx" and "warp-lang not installed" in why


def test_the_shipped_table_and_resolve():
    """The table the lead fills in has both GPU backends; explicit names pass through."""
    assert set(MEASURED_EVALS30_PER_S) == {"warp", "mjx"}
    assert resolve_backend("warp", 10) == ("warp", None)
    with pytest.raises(ValueError, match="allowed auto, mjx, warp, mujoco"):
        resolve_backend("cuda")
