"""Cost of each physics preset per simulated second on the batched backends (issue 14).

For every preset (registered in mjxevo.config, or a candidate of bench_evolved_fidelity.py)
and batch size: a padded heterogeneous batch of random valid bodies (5-15 modules, 4
controller sets, self-collision on) is rolled out for ``--duration`` simulated seconds on

- MJX (JAX implementation, ``mjxevo.sim.backends.mjx_backend.MjxSimulator``), and
- MuJoCo Warp (``mjxevo.sim.backends.warp_backend.WarpSimulator``) when that module exists (helper
  i11's backend; skipped with a note otherwise),

after one compiling rollout; the best of ``--repeats`` timed rollouts is reported as ms per
simulated second, ms per physics step and s per 30-s evaluation.  One process, one device.
RK4 does four force evaluations per step, so on a GPU its step costs about four implicit-
fast steps; solver iterations cost little where the solver converges early.

    python3 bench/bench_preset_cost.py --presets fast,f5-rk4,balanced --batches 150,900 --envs hills --out /tmp/preset-cost.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_evolved_fidelity import preset  # noqa: E402
from mjxevo import config as C  # noqa: E402
from mjxevo.body import random_body  # noqa: E402
from harness import write_json  # noqa: E402  (bench/ on the path)


def _simulators():
    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    sims = {"mjx": MjxSimulator}
    try:
        from mjxevo.sim.backends.warp_backend import WarpSimulator

        sims["warp"] = WarpSimulator
    except ImportError as e:  # the Warp backend is not merged (or warp is missing)
        print(f"note: no MuJoCo Warp backend here ({e}); MJX only", flush=True)
    return sims


def _block(out) -> None:
    import jax

    jax.block_until_ready([o for o in out if hasattr(o, "block_until_ready")])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="fast,f5-rk4,balanced")
    p.add_argument("--max-geom-pairs", default="", help="also run each preset with these MJX box-pair cull sizes, e.g. 64,256")
    p.add_argument("--backends", default="warp,mjx")
    p.add_argument("--batches", default="150,900")
    p.add_argument("--envs", default="hills")
    p.add_argument("--duration", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--time-budget", type=float, default=420.0, help="stop starting new rows after this many seconds")
    p.add_argument("--out", type=Path, default=Path("/tmp/preset-cost.json"))
    a = p.parse_args()
    import jax

    start = time.perf_counter()
    sims = _simulators()
    control = C.ControlConfig(duration=a.duration)
    rng = np.random.default_rng(0)
    body_cfg = C.BodyConfig()
    bodies = [random_body(rng, int(rng.integers(5, 16)), 4, geometry=body_cfg.geometry) for _ in range(64)]
    result = {"bench": "preset_cost", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "device": str(jax.devices()[0]),
              "command": " ".join(sys.argv), "rows": []}
    print(f"{'backend':7} {'preset':16} {'env':5} {'batch':>5} {'compile s':>9} {'ms/sim s':>9} {'ms/step':>8} {'s/30-s eval':>11} {'CPU ms/step':>8}", flush=True)
    for backend in a.backends.split(","):
        if backend not in sims:
            continue
        for env in a.envs.split(","):
            for batch in (int(b) for b in a.batches.split(",")):
                variants = [(name, None) for name in a.presets.split(",")]
                if backend == "mjx":  # the cull is MJX's (Warp has its own broadphase)
                    variants += [(name, int(k)) for name in a.presets.split(",") for k in a.max_geom_pairs.split(",") if k]
                for name, pairs in variants:
                    if time.perf_counter() - start > a.time_budget:
                        print(f"time budget spent: skipping {backend} {name} {env} {batch}", flush=True)
                        continue
                    physics = preset(name) if pairs is None else dataclasses.replace(preset(name), max_geom_pairs=pairs)
                    label = name if pairs is None else f"{name}/pairs{pairs}"
                    sim = sims[backend](body_cfg, C.TerrainConfig(env), physics, control, C.FitnessConfig(), batch_size=batch)
                    chosen = [bodies[i % len(bodies)] for i in range(batch)]
                    learned = rng.random((batch, 40)).astype(np.float32)
                    stacked = sim.stack(chosen, context=bodies)
                    t0 = time.perf_counter()
                    _block(sim.rollout(stacked, learned))
                    compile_s = time.perf_counter() - t0
                    runs, cpu = [], []
                    for _ in range(a.repeats):
                        t0, c0 = time.perf_counter(), time.process_time()
                        _block(sim.rollout(stacked, learned))
                        runs.append(time.perf_counter() - t0)
                        cpu.append(time.process_time() - c0)  # what a CPU device used, robust to a shared host
                    best = min(runs)
                    steps = control.control_steps * physics.substeps(control.control_dt)
                    row = {"backend": backend, "preset": label, "env": env, "batch": batch, "compile_s": compile_s,
                           "ms_per_sim_s": 1e3 * best / a.duration, "ms_per_step": 1e3 * best / steps, "s_per_30s_eval": best * 30 / a.duration,
                           "cpu_ms_per_step": 1e3 * min(cpu) / steps,
                           "physics": {k: getattr(physics, k) for k in ("timestep", "integrator", "iterations", "ls_iterations", "cone", "max_geom_pairs", "max_contacts")}}
                    result["rows"].append(row)
                    print(f"{backend:7} {label:16} {env:5} {batch:5d} {compile_s:9.1f} {row['ms_per_sim_s']:9.1f} {row['ms_per_step']:8.3f} {row['s_per_30s_eval']:11.2f} {row['cpu_ms_per_step']:8.3f}", flush=True)
                    write_json(a.out, result)
    write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
