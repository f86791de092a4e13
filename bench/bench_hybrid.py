"""`--backend hybrid` against each backend alone, and the host work of its C share (issue 20).

For each batch (bodies per step), on the paper study's own bodies (a terrain's runs of
experiments/paper.toml, their initial populations, handles of 10 as in the stream):

  * warp alone: MuJoCo Warp, a backend of exactly that batch;
  * mujoco alone: MuJoCo C on --workers processes (default: every core);
  * hybrid: the calibration of that batch (`mjxevo.sim.calibrate`, its own seconds counted),
    then `HybridBackend` with the share it chose, timed the same way; where the calibration
    finds no split, also the best forced split of --shares (what a split would have given);
  * ideal = 1 / (1 / T_warp + 1 / T_mujoco), the time if both sides shrank in proportion to
    their share; and whether hybrid is slower than the faster alone.  Where it keeps one
    backend (share 0 or 1), also against that side alone timed in the same interleaved
    rounds (``hybrid_over_its_side_alone``: the other ratio compares timings a minute apart,
    which on a GPU drift by ~3 %: H200 2026-12-22, 7.06 s and 7.29 s for the same work).

Host work of the C share, measured on the main thread:
  * prepare (MJCF text) per body;
  * dispatch: the main thread's CPU time in `HybridBackend.evaluate_many` beyond the GPU
    share's own (job building, the pool's hand-over, joining), per C body;
  * starvation: a fixed piece of host work (MJCF text of 20 bodies) timed alone and while a
    C share runs in the pool (the pool's threads share the main process's GIL).

Every time is the best of --reps after a warm-up call (compiles, captures, model caches),
scaled from --duration simulated seconds to the study's 30.  Bodies: at most --distinct
distinct ones, repeated to fill a batch (MuJoCo Warp's prepare is ~30 ms per body today).

    python bench/bench_hybrid.py --batches 8,16,32 --duration 0.5 --out bench/hybrid-cpu.json    # CPU (Warp's CPU device)
    python bench/bench_hybrid.py --batches 10,50,150,900 --workers 16 --out $OUT/hybrid.json     # GPU host

Prints a table and writes JSON after every batch.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo import run as R  # noqa: E402
from mjxevo.sim.calibrate import best_time  # noqa: E402
from mjxevo import study as S  # noqa: E402
from harness import write_json  # noqa: E402  (bench/ on the path)

STUDY_DURATION = 30.0


def _best(fn, reps: int) -> float:
    fn()  # warm-up: compiles, captures, fills the workers' model caches
    return best_time(fn, reps)


def _requests(backend, bodies, batch: int, context, rng, size: int = 10) -> list:
    """``batch`` rows in handles of ``size``, the distinct bodies repeated; each handle prepared once."""
    handles, requests, k = {}, [], 0
    distinct = max(1, len(bodies) // size)
    while sum(len(x) for _, x in requests) < batch:
        n = min(size, batch - sum(len(x) for _, x in requests))
        key = (k % distinct, n)
        if key not in handles:
            chosen = [bodies[(key[0] * size + i) % len(bodies)] for i in range(n)]
            handles[key] = backend.prepare(chosen, context)
        requests.append((handles[key], rng.random((n, 40)).astype(np.float32)))
        k += 1
    return requests


def _host_work(settings, bodies, workers: int, reps: int) -> dict:
    """The C share's host work in the main process, per C body: MJCF text (prepare), the main
    thread's CPU in `submit` (jobs, hand-over) and in collecting, the pool's own threads'
    CPU (pickling the jobs, unpickling results: what they can take of the GIL from the main
    thread); and a fixed main-thread workload (MJCF text of 20 bodies) alone and beside a
    running C share, wall and CPU (wall > CPU: the thread waited, for a core or the GIL)."""
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.sim import MujocoBackend

    s = settings
    t0 = time.perf_counter()
    for b in bodies:
        body_to_mjcf(b, s.body, s.terrain, s.physics, s.fitness.spawn_clearance)
    prepare_ms = (time.perf_counter() - t0) / len(bodies) * 1e3

    def workload():
        t0, c0 = time.perf_counter(), time.thread_time()
        for b in bodies[:20]:
            body_to_mjcf(b, s.body, s.terrain, s.physics, s.fitness.spawn_clearance)
        return time.perf_counter() - t0, time.thread_time() - c0

    c = MujocoBackend(settings, len(bodies), workers, processes=True)
    try:
        rng = np.random.default_rng(2)
        requests = [(c.prepare(bodies[i : i + 10]), rng.random((len(bodies[i : i + 10]), 40)).astype(np.float32)) for i in range(0, len(bodies), 10)]
        c.evaluate_many(requests)  # pool started, models compiled
        workload()
        rec = {k: [] for k in ("alone_wall", "alone_cpu", "beside_wall", "beside_cpu", "start_cpu", "collect_cpu", "pool_threads_cpu")}
        for _ in range(reps + 3):  # interleaved: a shared machine's load hits both alike
            w, cpu = workload()
            rec["alone_wall"].append(w), rec["alone_cpu"].append(cpu)
            p0, c0 = time.process_time(), time.thread_time()
            run = c.submit(requests)
            c1 = time.thread_time()
            w, cpu = workload()
            rec["beside_wall"].append(w), rec["beside_cpu"].append(cpu)
            c2 = time.thread_time()
            run.result()
            c3, p3 = time.thread_time(), time.process_time()
            rec["start_cpu"].append(c1 - c0), rec["collect_cpu"].append(c3 - c2)
            rec["pool_threads_cpu"].append((p3 - p0) - (c3 - c0))  # the process's CPU but the main thread's
    finally:
        c.close()
    best = {k: float(min(v)) for k, v in rec.items()}
    n = len(bodies)
    return {"prepare_ms_per_body": prepare_ms, "submit_main_thread_ms_per_body": best["start_cpu"] / n * 1e3,
            "collect_main_thread_ms_per_body": best["collect_cpu"] / n * 1e3, "pool_threads_ms_per_body": best["pool_threads_cpu"] / n * 1e3,
            "workload_alone_wall_s": best["alone_wall"], "workload_alone_cpu_s": best["alone_cpu"],
            "workload_beside_wall_s": best["beside_wall"], "workload_beside_cpu_s": best["beside_cpu"],
            "c_share_bodies": n, "c_workers": c.pool.workers}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="10,50,150,900")
    p.add_argument("--env", default="hills")
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per timed rollout (scaled to 30)")
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--workers", type=int, help="MuJoCo C processes alone (default: every core; the hybrid's: one fewer)")
    p.add_argument("--distinct", type=int, default=128, help="distinct bodies (repeated to fill a batch)")
    p.add_argument("--shares", default="0.3,0.5,0.7", help="forced splits tried where the calibration chose none")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "hybrid.json")
    a = p.parse_args()

    import jax

    from mjxevo.sim import MujocoBackend, WarpBackend
    from mjxevo.sim import calibrate as cal
    from mjxevo.sim.backends.hybrid import HybridBackend, default_cpu_workers

    if os.environ.get("WARP_CACHE_PATH"):
        import warp as wp

        wp.config.kernel_cache_dir = os.environ["WARP_CACHE_PATH"]
    data = S.load_study(a.study)
    data.update(envs=[a.env], duration=a.duration, backend="warp")
    configs = [cfg for g in S.plan_study(data, str(a.study)) for cfg in g.runs]
    settings = R.sim_settings(configs[0])
    bodies = [b for c in configs for b in R.initial_bodies(c)]
    distinct = bodies[:: max(1, len(bodies) // a.distinct)][: a.distinct]
    context = bodies
    cores = len(os.sched_getaffinity(0))
    alone_workers = a.workers or cores
    hybrid_workers = max(1, alone_workers - 1) if a.workers else default_cpu_workers()  # one core drives the GPU
    scale = STUDY_DURATION / a.duration
    res = {"machine": platform.node(), "cores": cores, "jax_device": str(jax.devices()[0].device_kind), "date": time.strftime("%Y-%m-%d %H:%M"),
           "argv": sys.argv[1:], "env": a.env, "duration": a.duration, "workers_alone": alone_workers, "workers_hybrid": hybrid_workers, "rows": []}
    rng = np.random.default_rng(0)

    def write():
        write_json(a.out, res, default=float)

    t_start = time.perf_counter()
    res["host_work"] = _host_work(settings, distinct[:40], hybrid_workers, a.reps)
    h = res["host_work"]
    print(f"host work of the C share per body: MJCF text {h['prepare_ms_per_body']:.2f} ms (prepare); main thread {h['submit_main_thread_ms_per_body']:.3f} ms "
          f"(submit) + {h['collect_main_thread_ms_per_body']:.3f} ms (result); the pool's threads {h['pool_threads_ms_per_body']:.3f} ms.  A main-thread workload "
          f"alone {h['workload_alone_wall_s'] * 1e3:.1f} ms wall / {h['workload_alone_cpu_s'] * 1e3:.1f} ms CPU, beside a running C share of "
          f"{h['c_share_bodies']} bodies on {h['c_workers']} workers {h['workload_beside_wall_s'] * 1e3:.1f} / {h['workload_beside_cpu_s'] * 1e3:.1f} ms", flush=True)
    write()
    print("\n| bodies | warp s | mujoco s | ideal s | hybrid s (share) | hybrid / ideal | hybrid / faster alone | its GPU / C share alone s | "
          "predicted hybrid s | calibration s | C share's main-thread CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for batch in [int(v) for v in a.batches.split(",") if v]:  # --batches "": the host work only
        row = {"batch": batch}
        w = WarpBackend(settings, batch, workers=1)
        try:
            req = _requests(w, distinct, batch, context, rng)
            row["warp_s"] = _best(lambda: w.evaluate_many(req), a.reps) * scale
        finally:
            w.close()
        c = MujocoBackend(settings, batch, alone_workers)
        try:
            req = _requests(c, distinct, batch, [], rng)
            row["mujoco_s"] = _best(lambda: c.evaluate_many(req), a.reps) * scale
        finally:
            c.close()
        row["ideal_s"] = 1.0 / (1.0 / row["warp_s"] + 1.0 / row["mujoco_s"])
        sizes = [10] * (batch // 10) + ([batch % 10] if batch % 10 else [])
        sample = R.calibration_sample(configs, batch, sizes)
        t0 = time.perf_counter()
        measured = cal.measure(sample, "warp", hybrid_workers)
        d, predicted = cal.choose(measured, "warp", batch, alone_workers, hybrid_workers, "hybrid")
        row["calibration_s"] = time.perf_counter() - t0
        row["share"], row["measured"] = d.gpu_share, measured
        row["predicted_s"] = {k: v * scale for k, v in predicted["predicted_s"].items()}  # at the study's 30 s

        def timed(share: float) -> dict:
            """Wall s of a hybrid step (30-s scaled), and of each side alone; the main thread's
            CPU s in the hybrid step and in its GPU share alone (their difference: the C share's
            host work on the main thread)."""
            workers = a.workers and (alone_workers if share == 0 else hybrid_workers)  # None: the hybrid's defaults
            hb = HybridBackend(settings, batch, share, workers=workers, handle_sizes=sizes)
            try:
                req = _requests(hb, distinct, batch, context, rng)
                gpu = [(hh.gpu, x[: hh.n_gpu]) for hh, x in req if hh.gpu is not None]
                cpu = [(hh.cpu, x[hh.n_gpu :]) for hh, x in req if hh.cpu is not None]
                out = {}
                cases = (("hybrid", lambda: hb.evaluate_many(req)), ("gpu_share_alone", lambda: hb.gpu.evaluate_many(gpu) if gpu else None),
                         ("cpu_share_alone", lambda: hb.cpu.evaluate_many(cpu) if cpu else None))
                for _, fn in cases:
                    fn()
                best = {name: (np.inf, np.inf) for name, _ in cases}
                for _ in range(a.reps):  # interleaved rounds: the card's drift between timings hits every case alike
                    for name, fn in cases:
                        t0, c0 = time.perf_counter(), time.thread_time()
                        fn()
                        wall, cpu_s = time.perf_counter() - t0, time.thread_time() - c0
                        best[name] = (min(best[name][0], wall), min(best[name][1], cpu_s))
                for name, (wall, cpu_s) in best.items():
                    out[f"{name}_s"], out[f"{name}_main_thread_cpu_s"] = wall * scale, cpu_s  # host work does not grow with the duration
                out["c_bodies"] = sum(len(x) for _, x in cpu)
                return out
            finally:
                hb.close()

        row["hybrid"] = timed(d.gpu_share)
        row["hybrid_s"] = row["hybrid"]["hybrid_s"]
        row["c_share_main_thread_cpu_s"] = row["hybrid"]["hybrid_main_thread_cpu_s"] - row["hybrid"]["gpu_share_alone_main_thread_cpu_s"]
        if d.gpu_share in (0.0, 1.0):
            row["forced"] = {str(f): timed(float(f)) for f in a.shares.split(",")}
        row["hybrid_over_ideal"] = row["hybrid_s"] / row["ideal_s"]
        row["hybrid_over_faster_alone"] = row["hybrid_s"] / min(row["warp_s"], row["mujoco_s"])
        if d.gpu_share in (0.0, 1.0):  # the one backend it keeps, timed in the same rounds as the hybrid step
            side = row["hybrid"]["gpu_share_alone_s" if d.gpu_share == 1 else "cpu_share_alone_s"]
            row["hybrid_over_its_side_alone"] = row["hybrid_s"] / side
        res["rows"].append(row)
        write()
        forced = ("; forced " + ", ".join(f"{k}: {v['hybrid_s']:.2f} (sides alone {v['gpu_share_alone_s']:.2f} / {v['cpu_share_alone_s']:.2f})"
                                          for k, v in row["forced"].items())) if "forced" in row else ""
        chosen = "hybrid" if 0 < d.gpu_share < 1 else ("warp" if d.gpu_share == 1 else "mujoco")
        hy = row["hybrid"]
        print(f"| {batch} | {row['warp_s']:.2f} | {row['mujoco_s']:.2f} | {row['ideal_s']:.2f} | {row['hybrid_s']:.2f} ({row['share']:g}){forced} | "
              f"{row['hybrid_over_ideal']:.2f} | {row['hybrid_over_faster_alone']:.2f} | {hy['gpu_share_alone_s']:.2f} / {hy['cpu_share_alone_s']:.2f} | "
              f"{row['predicted_s'][chosen]:.2f} | {row['calibration_s']:.1f} | {row['c_share_main_thread_cpu_s']:.3f} |", flush=True)
    res["bench_s"] = time.perf_counter() - t_start
    write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
