"""Which kernels a padded step's device time goes to (issue 29 item 3): the study's bodies in
today's one template against one body raw, kernel by kernel, on a GPU.

Bodies: the first --worlds initial bodies of --study (paper.toml: 750 flat, 150 hills for
900), in the template the warp backend builds for them (`bench_classes` scheme ``one``), and
the median body (by geoms) in as many worlds in its own model, with the same distinct
controllers (``raw-distinct``: its solver loop also waits for the slowest of its gaits), and the
body with the most dofs likewise (``raw-largest``).
Each case rolls out once (kernel compiles, graph capture), then once under Warp's CUDA
activity timing (CUPTI: every kernel inside the captured graphs, with its device time);
kernels are summed by name.  The table: the kernels that cost the template most, their
launches and device ms in each case, and the totals.

    python bench/bench_kernel_profile.py --worlds 900 --duration 1 --out kernel-profile.json   # on a GPU

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import re
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402


def kernel_name(name: str) -> str:
    """A kernel's name without Warp's prefix and the hash suffix of a specialised kernel."""
    name = name.removeprefix("forward kernel ").removeprefix("backward kernel ")
    return re.sub(r"_[0-9a-f]{6,}$", "", name)


def profile(sim, batch, learned) -> dict:
    """Device ms and launches per kernel name of one rollout (after a warm-up rollout)."""
    import warp as wp

    # Kernels inside a replayed CUDA graph reach CUPTI as one graph record, not kernel by kernel:
    # profile the same launches issued one by one (device times per kernel; the solver's while
    # loop then reads its condition on the host, which costs wall time, not kernel time).
    sim.capture = False
    sim._programs.clear()
    sim.rollout(batch, learned)
    wp.synchronize()
    t0 = time.perf_counter()
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN)
    sim.rollout(batch, learned)
    results = wp.timing_end()
    wall = time.perf_counter() - t0
    out: dict = {}
    for r in results:
        k = kernel_name(r.name)
        ms, n = out.get(k, (0.0, 0))
        out[k] = (ms + r.elapsed, n + 1)
    return dict(wall_s=wall, kernel_ms=sum(ms for ms, _ in out.values()), launches=sum(n for _, n in out.values()),
                kernels={k: dict(ms=ms, launches=n) for k, (ms, n) in sorted(out.items(), key=lambda kv: -kv[1][0])})


def summed(parts: list[dict]) -> dict:
    """The profiles of a scheme's programs (each rolled out alone) added up: walls, kernel ms and launches."""
    kernels: dict = {}
    for part in parts:
        for k, v in part["kernels"].items():
            ms, n = kernels.get(k, (0.0, 0))
            kernels[k] = (ms + v["ms"], n + v["launches"])
    return dict(programs=len(parts), wall_s=sum(p["wall_s"] for p in parts), kernel_ms=sum(p["kernel_ms"] for p in parts),
                launches=sum(p["launches"] for p in parts),
                kernels={k: dict(ms=ms, launches=n) for k, (ms, n) in sorted(kernels.items(), key=lambda kv: -kv[1][0])})


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--worlds", type=int, default=900)
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds profiled (the rollout's length)")
    p.add_argument("--schemes", default="one", help="bench_classes schemes profiled against raw-distinct (a scheme of several templates: each rolled out alone, kernels summed)")
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--kernel-cache", default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "kernel-profile.json")
    a = p.parse_args()
    import warp as wp

    if a.kernel_cache:
        wp.config.kernel_cache_dir = a.kernel_cache
    import bench_classes as BC

    pairs = BC.study_bodies(a.study, a.worlds)
    pairs = [(dataclasses.replace(c, control=dataclasses.replace(c.control, duration=a.duration)), b) for c, b in pairs]
    learned = np.random.default_rng(0).random((len(pairs), 40)).astype(np.float32)
    res = dict(bench="kernel_profile", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:], worlds=len(pairs), cases={})
    for scheme in a.schemes.split(","):
        parts = [profile(sim, batch, learned[order]) for _, sim, batch, order in BC.make_sims(scheme, pairs, BC.partition(scheme, pairs), a.device)]
        res["cases"][scheme] = summed(parts)
        write_json(a.out, res)
    models = BC.compile_raw(pairs)
    k, raw, raw_batch = BC.median_raw(pairs, models, a.device)
    res["cases"]["raw-distinct"] = dict(profile(raw, raw_batch, learned), body=f"{pairs[k][0].terrain.name}, {models[k].ngeom} geoms")
    write_json(a.out, res)
    k, big, big_batch = BC.median_raw(pairs, models, a.device, largest=True)
    res["cases"]["raw-largest"] = dict(profile(big, big_batch, learned), body=f"{pairs[k][0].terrain.name}, {models[k].ngeom} geoms, {models[k].nv} dofs")
    write_json(a.out, res)
    rd = res["cases"]["raw-distinct"]
    for scheme in a.schemes.split(",") + ["raw-largest"]:
        one = res["cases"][scheme]
        table = Table([("kernel", 48, "s"), (f"{scheme[:6]} ms", 9, ".1f"), ("n", 7, "d"), ("raw ms", 9, ".1f"), ("n", 7, "d"), ("extra ms", 9, ".1f")])
        table.print_header()
        names = sorted(set(one["kernels"]) | set(rd["kernels"]),
                       key=lambda n: -(one["kernels"].get(n, {}).get("ms", 0.0) - rd["kernels"].get(n, {}).get("ms", 0.0)))
        for n in names[: a.top]:
            o, r = one["kernels"].get(n, dict(ms=0.0, launches=0)), rd["kernels"].get(n, dict(ms=0.0, launches=0))
            table.print_row(n[:48], o["ms"], o["launches"], r["ms"], r["launches"], o["ms"] - r["ms"])
        table.print_row("all kernels", one["kernel_ms"], one["launches"], rd["kernel_ms"], rd["launches"], one["kernel_ms"] - rd["kernel_ms"])
        print(f"wall of the profiled rollout: {scheme} {one['wall_s']:.2f} s, raw-distinct {rd['wall_s']:.2f} s ({a.duration} s simulated)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
