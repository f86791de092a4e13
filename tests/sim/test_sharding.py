"""The batch sharded over 4 (forced host) devices gives the same results as one device."""

import json
import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, sys
import numpy as np
import jax
from mjxevo.body import random_body
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PHYSICS_PRESETS, TerrainConfig
from mjxevo.sim.backends.mjx_backend import MjxSimulator
assert len(jax.devices()) == 4, jax.devices()
rng = np.random.default_rng(0)
bodies = [random_body(rng, int(rng.integers(4, 8)), 2) for _ in range(8)]
learned = rng.random((8, 40)).astype(np.float32)
out = {}
for n in (1, 4):
    sim = MjxSimulator(BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["fast"], ControlConfig(duration=0.5), FitnessConfig(), batch_size=8, devices=n)
    batch = sim.stack(bodies)
    f, bad = sim.rollout(batch, learned)
    out[n] = {"fitness": np.asarray(f).tolist(), "shards": len(f.sharding.device_set)}
print(json.dumps(out))
"""


def test_four_devices_equal_one():
    # Keep the caller's XLA flags (e.g. --xla_cpu_max_isa, README's CI note) and add the devices.
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["1"]["shards"] == 1 and out["4"]["shards"] == 4
    # The two programs differ in their per-device batch (8 vs 2 rows), so float32 rounding may
    # differ: measured 3e-8 m (SSE4.2) and 6e-8 m (AVX2) after 0.5 s, about an ulp of a
    # position of 1 m; 1e-6 m leaves 15x.  Bodies dealt to the wrong rows: >= 9e-6 m apart.
    assert out["1"]["fitness"] == pytest.approx(out["4"]["fitness"], abs=1e-6)
    assert len(set(out["1"]["fitness"])) > 1


def test_devices_flag_is_validated(capsys, tmp_path):
    from mjxevo.run import main

    assert main(["--backend", "mjx", "--devices", "64", "--generations", "0", "--population", "2", "--offspring", "2", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "--devices 64: allowed 1..1" in capsys.readouterr().err
