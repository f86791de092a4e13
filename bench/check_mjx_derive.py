"""Issue 19 on a GPU: what mj_setConst derives, derived for an MJX batch on the device.

The MJX backend on a GPU writes a body's values on the host and derives the rest on the device
(mjxevo.sim.templates.derive).  This checks, on the default JAX device, that every leaf of a batch of
random bodies (flat and box hills in one batch) equals the compiler's to float32 tolerance
(tests/sim/test_derive.py does the same on the CPU), and times the derivation of a batch of
--worlds worlds (device seconds a submit spends on it, after its compile).

    python bench/check_mjx_derive.py --out bench/mjx-derive-gpu.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from harness import write_json  # noqa: E402  (bench/ on the path)

RTOL, ATOL = 2e-5, 2e-6  # tests/sim/test_derive.py's


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bodies", type=int, default=24, help="bodies compared with the compiler (half flat, half hills)")
    p.add_argument("--worlds", default="150,900,3300", help="batch sizes the derivation is timed at")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "mjx-derive.json")
    a = p.parse_args()
    import jax

    from mjxevo.body import random_body
    from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset
    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    body, hills, flat = BodyConfig(), TerrainConfig(name="hills"), TerrainConfig(name="flat")
    rng = np.random.default_rng(3)
    bodies = [random_body(rng, int(rng.integers(2, 26)), int(rng.integers(1, 5)), geometry=body.geometry) for _ in range(a.bodies)]
    half = a.bodies // 2
    sim = MjxSimulator(body, hills, physics_preset("euler"), ControlConfig(), FitnessConfig(), a.bodies, world=hills, derive_on_device=True)
    assert not sim.fit(bodies, bodies)
    parts = [(bodies[:half], flat), (bodies[half:], hills)]
    written = [sim.host_batch(b, t) for b, t in parts]
    derived = sim.device_batch(written, a.bodies)
    sim.derive_on_device = False
    oracle = sim.device_batch([sim.host_batch(b, t, compiled=True) for b, t in parts], a.bodies)
    sim.derive_on_device = True
    paths, _ = jax.tree_util.tree_flatten_with_path(derived.model)
    worst, failed = {}, []
    for (path, x), y in zip(paths, jax.tree.leaves(oracle.model)):
        x, y = np.asarray(x), np.asarray(y)
        key = jax.tree_util.keystr(path)
        if x.dtype.kind == "f" and x.size:
            worst[key] = float((np.abs(x - y) / (np.abs(y) + 1e-6)).max())
        if not np.allclose(x, y, rtol=RTOL, atol=ATOL):
            failed.append(key)
    rows = []
    for n in [int(w) for w in a.worlds.split(",")]:
        host = sim.host_batch([bodies[k % a.bodies] for k in range(min(n, a.bodies))], hills)
        t0 = time.perf_counter()
        jax.block_until_ready(sim.device_batch([host], n).model)
        first = time.perf_counter() - t0
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(sim.device_batch([host], n).model)
            times.append(time.perf_counter() - t0)
        sim.derive_on_device = False
        t0 = time.perf_counter()
        for _ in range(5):
            jax.block_until_ready(sim.device_batch([host], n).model)
        sent = (time.perf_counter() - t0) / 5
        sim.derive_on_device = True
        rows.append(dict(worlds=n, first_s=first, batch_with_derive_s=float(np.median(times)), batch_without_s=sent))
    out = dict(device=str(jax.devices()[0]), passed=not failed, failed=failed, worst_relative=dict(sorted(worst.items(), key=lambda kv: -kv[1])[:8]),
               rows=rows, date=time.strftime("%Y-%m-%d %H:%M"))
    write_json(a.out, out)
    print(f"check_mjx_derive on {out['device']}: {'PASS' if out['passed'] else 'FAIL ' + ', '.join(failed)}")
    print("| worlds | first batch (compile) s | batch with derivation s | without s |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['worlds']} | {r['first_s']:.2f} | {r['batch_with_derive_s']:.4f} | {r['batch_without_s']:.4f} |")
    return 0 if out["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
