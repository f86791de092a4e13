"""Latency of one batched physics step (the bound on every sequential BO loop).

A BO step is one 6000-step rollout, so a run's wall time is set by how long one
`mjx.step` takes at small batches, not by throughput.  This measures ms per physics
step of the padded template rollout at a few batch sizes, for several ways of running
the same compiled program:

  * ``default``: as shipped;
  * ``graphs``: XLA command buffers (CUDA graphs) also for while loops and conditionals,
    so the solver's loops and the rollout's scan stop syncing with the host every trip;
  * ``unroll``: the 10 physics substeps of a control tick unrolled into one loop body;
  * ``graphs_unroll``: both.

Each variant runs in its own process (XLA flags are read at start-up).

    python bench/bench_latency.py --batches 1,64,1024 --envs hills --out bench/latency.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from harness import Table, first_and_best, write_json

ROOT = Path(__file__).resolve().parents[1]
_GRAPHS = "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
VARIANTS = {
    "default": ({}, 1),
    "graphs": ({"XLA_FLAGS": _GRAPHS}, 1),
    "unroll": ({}, 10),
    "graphs_unroll": ({"XLA_FLAGS": _GRAPHS}, 10),
}
TABLE = Table([("variant", 8, ""), ("env", 6, ""), ("batch", 6, "d"), ("compile s", 9, ".1f"), ("ms/step", 8, ".3f"), ("s/30-s eval", 11, ".2f")])


def child(env: str, batches: list[int], unroll: int, duration: float) -> list[dict]:
    sys.path.insert(0, str(ROOT))
    import jax
    import numpy as np

    from mjxevo.body import random_body
    from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig
    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    physics = PHYSICS_PRESETS["fast"]
    control = ControlConfig(duration=duration)
    steps = control.control_steps * physics.substeps(control.control_dt)
    rng = np.random.default_rng(1)
    bodies = [random_body(rng, int(rng.integers(5, 16)), 4) for _ in range(64)]
    learned = rng.random((64, 40)).astype(np.float32)
    rows = []
    for batch in batches:
        sim = MjxSimulator(BodyConfig(), TerrainConfig(env), physics, control, FitnessConfig(), batch_size=batch, unroll=unroll)
        sim.fit(bodies)
        idx = np.arange(batch) % len(bodies)
        stacked = sim.stack([bodies[i] for i in idx])
        first, run = first_and_best(lambda: jax.block_until_ready(sim.rollout(stacked, learned[idx])), repeats=3)
        rows.append(dict(env=env, batch=batch, unroll=unroll, compile_s=max(0.0, first - run), run_s=run,
                         ms_per_step=1e3 * run / steps, s_per_30s_eval=run * 30.0 / duration,
                         device=str(jax.devices()[0].device_kind)))
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1,64,1024")
    p.add_argument("--envs", default="hills")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"any of {', '.join(VARIANTS)}")
    p.add_argument("--duration", type=float, default=1.0)
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per variant process")
    p.add_argument("--out", type=Path, default=Path("bench/latency.json"))
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args()
    batches = [int(b) for b in a.batches.split(",")]
    if a.child:
        env, unroll = a.child.split(":")
        print(json.dumps(child(env, batches, int(unroll), a.duration)))
        return 0
    unknown = set(a.variants.split(",")) - set(VARIANTS)
    if unknown:
        p.error(f"--variants {','.join(sorted(unknown))}: allowed {', '.join(VARIANTS)}")
    result = {"bench": "latency", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "argv": sys.argv[1:], "rows": []}
    TABLE.print_header()
    for name in a.variants.split(","):
        extra, unroll = VARIANTS[name]
        for env in a.envs.split(","):
            cmd = [sys.executable, __file__, "--child", f"{env}:{unroll}", "--batches", a.batches, "--duration", str(a.duration)]
            try:
                done = subprocess.run(cmd, env={**os.environ, **extra}, capture_output=True, text=True, timeout=a.timeout)
                rows = json.loads(done.stdout.strip().splitlines()[-1]) if done.returncode == 0 else None
                error = None if rows is not None else (done.stderr.strip().splitlines() or ["failed"])[-1][:200]
            except subprocess.TimeoutExpired:
                rows, error = None, f"timed out after {a.timeout:.0f} s"
            if rows is None:
                result["rows"].append(dict(variant=name, env=env, error=error))
                print(f"{name:8} {env:6} error: {error}", flush=True)
            for r in rows or []:
                r["variant"] = name
                result["rows"].append(r)
                TABLE.print_row(name, env, r["batch"], r["compile_s"], r["ms_per_step"], r["s_per_30s_eval"])
            write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
