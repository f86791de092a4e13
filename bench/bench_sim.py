"""Throughput of the batched simulator: padded heterogeneous MJX vs raw MJX vs MuJoCo C.

For each terrain and batch size B, in the same process:
  * padded: B bodies drawn from ``--distinct`` different random bodies, all in one template;
  * raw: one fixed body in its own unpadded model, replicated B times (the MJX baseline);
  * mujoco: the distinct bodies on MuJoCo C over ``--cpu-workers`` processes.
Each MJX row reports its compile time separately from the timed (second) call.

    python bench/bench_sim.py --batches 1,64,1024,8192,32768 --envs flat,hills --out bench/sim.json

Prints a table and writes JSON (rewritten after every row, so a cut-off run keeps its rows).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from harness import write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjxevo.body import random_body  # noqa: E402
from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PHYSICS_PRESETS, TerrainConfig  # noqa: E402


def device_name() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def bodies_for(seed: int, n: int, lo: int, hi: int):
    rng = np.random.default_rng(seed)
    return [random_body(rng, int(rng.integers(lo, hi + 1)), 4) for _ in range(n)], rng.random((n, 40)).astype(np.float32)


def time_mjx(sim, bodies, learned, batch):
    import jax

    idx = np.arange(batch) % len(bodies)
    t0 = time.perf_counter()
    stacked = sim.stack([bodies[i] for i in idx])
    host_s = time.perf_counter() - t0
    x = learned[idx]
    t0 = time.perf_counter()
    jax.block_until_ready(sim.rollout(stacked, x))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    f, bad = sim.rollout(stacked, x)
    jax.block_until_ready(f)
    run_s = time.perf_counter() - t0
    return dict(host_stack_s=host_s, compile_s=max(0.0, first_s - run_s), run_s=run_s, nonfinite=int(np.asarray(bad).sum()))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1,64,1024")
    p.add_argument("--envs", default="flat,hills")
    p.add_argument("--physics", default="fast")
    p.add_argument("--duration", type=float, default=2.0, help="simulated seconds per rollout (results scale to 30 s)")
    p.add_argument("--distinct", type=int, default=256)
    p.add_argument("--min-modules", type=int, default=5)
    p.add_argument("--max-modules", type=int, default=15)
    p.add_argument("--cpu-workers", type=int, default=os.cpu_count())
    p.add_argument("--cpu-evals", type=int, default=0, help="MuJoCo C evaluations per terrain (0: 4 per worker)")
    p.add_argument("--cpu-duration", type=float, default=0.0, help="simulated seconds per MuJoCo C evaluation (0: --duration)")
    p.add_argument("--hill-geometry", default="auto", help="auto | boxes | hfield")
    p.add_argument("--max-contacts", type=int, default=None, help="override the preset's MJX contact cap (0: none)")
    p.add_argument("--solver", default=None, help="override the preset's solver: Newton | CG")
    p.add_argument("--iterations", type=int, default=None, help="override the preset's solver iterations")
    p.add_argument("--skip-raw", action="store_true")
    p.add_argument("--unroll", type=int, default=1, help="physics substeps unrolled per device loop iteration")
    p.add_argument("--time-budget", type=float, default=1e9, help="stop starting new rows after this many seconds")
    p.add_argument("--out", type=Path, default=Path("bench/sim.json"))
    a = p.parse_args()

    from mjxevo.sim.backends.cpu import CpuJob, CpuPool
    from mjxevo.sim.backends.mjx_backend import MjxSimulator, compile_count
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.control import hinge_genes

    start = time.perf_counter()
    physics = PHYSICS_PRESETS[a.physics]
    if a.solver is not None:
        physics = dataclasses.replace(physics, solver=a.solver)
    if a.iterations is not None:
        physics = dataclasses.replace(physics, iterations=a.iterations)
    if a.max_contacts is not None:
        physics = dataclasses.replace(physics, max_contacts=a.max_contacts)
    control = ControlConfig(duration=a.duration)
    steps = control.control_steps * physics.substeps(control.control_dt)
    scale = 30.0 / a.duration
    body_cfg, fit_cfg = BodyConfig(), FitnessConfig()
    result = {
        "bench": "sim", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "device": device_name(), "host": platform.node(),
        "cpu_count": os.cpu_count(), "physics": dataclasses.asdict(physics), "duration_s": a.duration,
        "steps_per_rollout": steps, "unroll": a.unroll, "hill_geometry": a.hill_geometry, "argv": sys.argv[1:], "rows": [],
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)

    def save():
        write_json(a.out, result)

    print(f"{'env':6} {'backend':8} {'batch':>6} {'nodes':>5} {'geoms':>5} {'compile s':>9} {'run s':>8} {'evals30/s':>10} {'Msteps/s':>9} {'vs raw':>7}")
    for env in a.envs.split(","):
        terrain = TerrainConfig(env, hill_geometry=a.hill_geometry)
        bodies, learned = bodies_for(1, a.distinct, a.min_modules, a.max_modules)
        fixed = sorted(bodies, key=lambda b: b.n_modules)[len(bodies) // 2]
        for batch in [int(b) for b in a.batches.split(",")]:
            for kind in ("padded", "raw"):
                if kind == "raw" and a.skip_raw:
                    continue
                if time.perf_counter() - start > a.time_budget:
                    print("time budget spent; stopping", file=sys.stderr)
                    save()
                    return 0
                if kind == "padded":
                    sim = MjxSimulator(body_cfg, terrain, physics, control, fit_cfg, batch_size=batch, unroll=a.unroll)
                    sim.fit(bodies)
                    use = bodies
                else:
                    sim = MjxSimulator(body_cfg, terrain, physics, control, fit_cfg, batch_size=batch, geom_headroom=0, geom_headroom_factor=1.0, lookahead_adds=0, unroll=a.unroll)
                    use = [fixed]
                row = dict(env=env, backend=f"mjx-{kind}", batch=batch)
                try:
                    c0 = compile_count()
                    row.update(time_mjx(sim, use, learned, batch))
                    row["compiles"] = compile_count() - c0
                    row.update(nodes=sim.template.n_nodes, geoms=sim.template.n_geoms)
                    row["evals30_per_s"] = batch / row["run_s"] / scale
                    row["robot_steps_per_s"] = batch * steps / row["run_s"]
                except Exception as e:  # e.g. out of device memory at the largest batches
                    row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
                result["rows"].append(row)
                raw = next((r for r in result["rows"] if r["env"] == env and r["batch"] == batch and r["backend"] == "mjx-raw" and "run_s" in r), None)
                pad = next((r for r in result["rows"] if r["env"] == env and r["batch"] == batch and r["backend"] == "mjx-padded" and "run_s" in r), None)
                if raw and pad:
                    pad["ratio_vs_raw"] = raw["run_s"] / pad["run_s"]
                if "error" in row:
                    print(f"{env:6} {kind:8} {batch:6d} error: {row['error']}")
                else:
                    ratio = f"{pad['ratio_vs_raw']:.2f}" if (raw and pad and kind == 'raw') else ""
                    print(f"{env:6} {kind:8} {batch:6d} {row['nodes']:5d} {row['geoms']:5d} {row['compile_s']:9.1f} {row['run_s']:8.3f} {row['evals30_per_s']:10.1f} {row['robot_steps_per_s'] / 1e6:9.3f} {ratio:>7}", flush=True)
                save()
        # MuJoCo C on all cores: the same distinct bodies, same preset (30-s evaluations
        # with --cpu-duration 30, so per-job overhead does not flatter MJX).
        n = a.cpu_evals or 4 * a.cpu_workers
        cpu_control = ControlConfig(duration=a.cpu_duration or a.duration)
        cpu_steps = cpu_control.control_steps * physics.substeps(cpu_control.control_dt)
        cpu_scale = 30.0 / cpu_control.duration
        jobs = []
        for i in range(n):
            b = bodies[i % len(bodies)]
            xml = body_to_mjcf(b, body_cfg, terrain, physics)
            jobs.append(CpuJob(xml, hinge_genes(b, learned[i % len(bodies)]), b.neighbour_matrix()))
        with CpuPool(cpu_control, fit_cfg, body_cfg.geometry.joint_range, workers=a.cpu_workers) as pool:
            pool.map(jobs[: a.cpu_workers])  # start the workers, compile their first models
            t0 = time.perf_counter()
            pool.map(jobs)
            run_s = time.perf_counter() - t0
        row = dict(env=env, backend="mujoco-c", batch=n, workers=a.cpu_workers, run_s=run_s, duration_s=cpu_control.duration,
                   evals30_per_s=n / run_s / cpu_scale, robot_steps_per_s=n * cpu_steps / run_s)
        result["rows"].append(row)
        print(f"{env:6} {'mujoco':8} {n:6d} {'':5} {'':5} {'':9} {run_s:8.3f} {row['evals30_per_s']:10.1f} {row['robot_steps_per_s'] / 1e6:9.3f}   ({a.cpu_workers} workers)", flush=True)
        save()
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
