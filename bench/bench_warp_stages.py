"""Where a padded MuJoCo Warp step goes (issue 19 item 4): per-stage times, padded vs raw.

A padded step costs 2.2x the raw body's at 900 bodies on an H200 (0.815 against 0.365 ms,
hills).  This times the stages of `mjw.step` (MuJoCo Warp's own `event_scope` marks:
kinematics, collision with its broadphase and narrowphases, constraints, the solver, ...)
with MuJoCo Warp's EventTracer (CUDA events around each stage) on one batch of each of:

  raw           the median body, replicated, in its own unpadded template (bench_backends' raw);
  padded-same   the same body, replicated, in the padded template of all --distinct bodies:
                what the padding alone costs;
  padded-mixed  the --distinct bodies cycled (bench_backends' padded): padding + bigger bodies;
  tight-mixed   the same bodies in a template without headroom and look-ahead (the union of
                the bodies in flight only: issue 19's "fewer slots").

Per config it also reports the template's size (geoms, dofs), the broadphase's candidate
pairs (MuJoCo Warp's NXN list; --broadphases also times others on padded-mixed), the contact and constraint capacity, and the contacts found.
The stages are timed uncaptured (one launch after another, as the captured graph replays
them; the graph saves launch overhead, which the table's total shows apart).  On Warp's CPU
device (no CUDA events) each stage is timed with the host clock instead: a CPU launch is
synchronous, so the times are right, though dominated by launch overhead.

    python bench/bench_warp_stages.py --worlds 900 --envs hills --out bench/warp-stages.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace


sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_backends  # noqa: E402  (bench/ on the path: its bodies, batches and templates)
from harness import write_json  # noqa: E402

CONFIGS = ("raw", "padded-same", "padded-mixed", "tight-mixed")


def _host_clock_events(wp) -> None:
    """Warp's CPU device has no timing events: stand host-clock stamps in for them (a CPU
    launch returns when its kernel has run)."""

    class Stamp:
        def __init__(self, enable_timing=True):
            self.t = None

    def record(event, *args, **kwargs):
        event.t = time.perf_counter()

    wp.Event = Stamp
    wp.record_event = record
    wp.get_event_elapsed_time = lambda beg, end: (end.t - beg.t) * 1e3


def _flatten(trace: dict, prefix: str = "") -> dict[str, tuple[float, int]]:
    """{stage path: (total ms, calls)} of an EventTracer trace."""
    out = {}
    for name, (events, sub) in trace.items():
        path = f"{prefix}{name}"
        out[path] = (float(sum(events)), len(events))
        out.update(_flatten(sub, path + "/"))
    return out


def measure(kind: str, env: str, worlds: int, steps: int, s: dict, device: str | None, broadphase: str | None = None) -> dict:
    import warp as wp

    from mjxevo.sim.backends.warp_backend import WarpSimulator
    from mjxevo.sim.backends.warp_program import mjw
    from mujoco.mjx.third_party.mujoco_warp._src import warp_util

    template = bench_backends._template_kwargs("padded" if kind.startswith("padded") else "raw")
    sim = WarpSimulator(s["body"], s["terrain"](env), s["physics"], s["control"], s["fit"], batch_size=worlds, device=device,
                        broadphase=broadphase, **template)
    # bench_backends' raw batch (the median body) or padded batch (the bodies cycled); padded-same:
    # the raw batch in the template grown for all the bodies.
    bodies, learned, context = bench_backends._batch_bodies(s, "raw" if kind in ("raw", "padded-same") else "padded", worlds)
    if kind == "padded-same":
        context = s["bodies"]
    sim.fit(context)
    batch = sim.stack(bodies)
    t0 = time.perf_counter()
    sim.rollout(batch, learned)  # builds the program: compiles kernels, captures the graphs
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.rollout(batch, learned)
    graph_s = time.perf_counter() - t0
    program = next(iter(sim._programs.values()))
    m, d = program.model, program.data
    total_steps = s["control"].control_steps * s["physics"].substeps(s["control"].control_dt)
    with wp.ScopedDevice(program.device):
        # The worlds as the rollout left them (walking, in contact): time `steps` more steps.
        for _ in range(3):
            mjw.step(m, d)
        wp.synchronize_device()
        t0 = time.perf_counter()
        with warp_util.EventTracer() as tracer:
            for _ in range(steps):
                mjw.step(m, d)
            wp.synchronize_device()
            stages = _flatten(tracer.trace())
        eager_s = time.perf_counter() - t0
        nacon = int(d.nacon.numpy()[0])
    pairs = getattr(m, "nxn_geom_pair_filtered", None)
    return dict(
        config=kind if broadphase is None else f"{kind}/{broadphase}", env=env, worlds=worlds, device=str(program.device), first_s=first,
        graph_ms_per_step=graph_s / total_steps * 1e3, eager_ms_per_step=eager_s / steps * 1e3,
        ngeom=int(m.ngeom), nv=int(m.nv), nbody=int(m.nbody), nxn_pairs=None if pairs is None else int(pairs.shape[0]),
        naconmax=int(program.naconmax), njmax=int(program.njmax), contacts_per_world=nacon / worlds,
        stages={k: {"ms_per_step": v / steps, "calls_per_step": n / steps} for k, (v, n) in stages.items()},
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, default=900)
    p.add_argument("--envs", default="hills,flat")
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--steps", type=int, default=50, help="physics steps timed per config (default 50)")
    p.add_argument("--duration", type=float, default=1.0, help="s of the rollout before the timed steps (default 1)")
    p.add_argument("--distinct", type=int, default=64)
    p.add_argument("--min-modules", type=int, default=5)
    p.add_argument("--max-modules", type=int, default=15)
    p.add_argument("--physics", default="euler")
    p.add_argument("--broadphases", default="", help="also time these broadphases (e.g. sap_tile,sap_segmented) on padded-mixed")
    p.add_argument("--device", default=None, help="Warp device (default: the GPU if there is one)")
    p.add_argument("--kernel-cache", default=None)
    p.add_argument("--out", type=Path, default=Path("bench/warp-stages.json"))
    a = p.parse_args()
    import warp as wp

    if a.kernel_cache:
        wp.config.kernel_cache_dir = a.kernel_cache
    s = bench_backends._setup(SimpleNamespace(min_modules=a.min_modules, max_modules=a.max_modules, distinct=a.distinct, physics=a.physics,
                                              duration=a.duration, batches=str(a.worlds)))
    device = wp.get_device(a.device)
    if not device.is_cuda:
        _host_clock_events(wp)
    result = {"bench": "warp_stages", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.node(), "device": str(device),
              "argv": sys.argv[1:], "rows": []}
    for env in a.envs.split(","):
        for kind in a.configs.split(","):
            for broadphase in [None] + ([b for b in a.broadphases.split(",") if b] if kind == "padded-mixed" else []):
                r = measure(kind, env, a.worlds, a.steps, s, a.device, broadphase)
                result["rows"].append(r)
                write_json(a.out, result)
                print(f"{env} {r['config']}: graph {r['graph_ms_per_step']:.3f} ms/step, eager {r['eager_ms_per_step']:.3f}; ngeom {r['ngeom']} nv {r['nv']} "
                      f"pairs {r['nxn_pairs']} contacts/world {r['contacts_per_world']:.1f} (cap {r['naconmax'] // r['worlds']})", flush=True)
    # The table: the stages that cost most in the padded-mixed config, each config's ms per step.
    for env in a.envs.split(","):
        rows = [r for r in result["rows"] if r["env"] == env]
        lead = next((r for r in rows if r["config"] == "padded-mixed"), rows[0])
        top = sorted(lead["stages"], key=lambda k: -lead["stages"][k]["ms_per_step"])[:14]
        print(f"\n{env}, {a.worlds} worlds, ms per physics step ({device}):")
        print("| stage | " + " | ".join(r["config"] for r in rows) + " |")
        print("|---|" + "---|" * len(rows))
        for k in ["(graph replay, whole step)", "(eager, whole step)"] + top:
            if k.startswith("(graph"):
                cells = [f"{r['graph_ms_per_step']:.3f}" for r in rows]
            elif k.startswith("(eager"):
                cells = [f"{r['eager_ms_per_step']:.3f}" for r in rows]
            else:
                cells = [f"{r['stages'].get(k, {}).get('ms_per_step', 0.0):.3f}" for r in rows]
            print(f"| {k} | " + " | ".join(cells) + " |")
        print("| geoms / dofs / NXN pairs | " + " | ".join(f"{r['ngeom']} / {r['nv']} / {r['nxn_pairs']}" for r in rows) + " |")
        print("| contacts per world (capacity) | " + " | ".join(f"{r['contacts_per_world']:.1f} ({r['naconmax'] // r['worlds']})" for r in rows) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
