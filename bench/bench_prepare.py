"""Host work of a template backend: preparing new bodies, and a template growth (issue 19).

`prepare` is what a study's host does for every new body on the warp and mjx backends: fit
it into the template and write its rows (mjxevo.sim.templates.writer).  Measured in CPU seconds of
this process (one core; the machine may be shared), for new bodies made as evolution makes
them (random bodies of --modules modules, validated with the module geometry, so their
layouts are kept from their validation), in chunks of 10 (a run's offspring) and 100:

  * written: the template writer (what `prepare` does);
  * compiled: the same rows through MJCF and MuJoCo's compiler (the oracle, and what
    `prepare` did before issue 19);
  * growth: --live bodies prepared in chunks of 10 (a study step's handles), then a body
    that does not fit: the growth (`fit`, union of the bodies and their look-ahead) and
    the rewrite of every live row into the new template, as the next step does it; once on
    each of --repeats fresh backends (other live bodies), the median reported.

    python bench/bench_prepare.py --out bench/prepare-cpu.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from harness import write_json  # noqa: E402  (bench/ on the path)


def cpu() -> float:
    return time.process_time()


def make_backend(name: str, terrain, batch: int):
    """``warp-device`` / ``mjx-device``: the backend as on a GPU, where what mj_setConst
    would derive is derived on the device (MuJoCo Warp's set_const; mjxevo.sim.templates.derive for
    MJX) and the host writes the values only (the host's share of prepare; on this CPU both
    backends derive on the host, which is faster here)."""
    from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, physics_preset
    from mjxevo.sim import SimSettings, make_backend as make

    settings = SimSettings(BodyConfig(), terrain, physics_preset("euler"), ControlConfig(), FitnessConfig())
    backend = make(name.removesuffix("-device"), settings, batch, workers=1)
    if name.endswith("-device"):
        backend.sim.derive_on_device = True
    return backend


def new_bodies(n: int, seed: int, modules: tuple[int, int]):
    from mjxevo.body import random_body
    from mjxevo.config import BodyConfig

    g = BodyConfig().geometry
    rng = np.random.default_rng(seed)
    bodies = [random_body(rng, int(rng.integers(modules[0], modules[1] + 1)), int(rng.integers(1, 5)), geometry=g) for _ in range(n)]
    assert all(b.is_valid(30, g) for b in bodies)  # as the EA validates its offspring (keeps the layout)
    return bodies


def measure(name: str, env: str, a) -> dict:
    from mjxevo.config import TerrainConfig

    terrain = TerrainConfig(name=env)
    backend = make_backend(name, terrain, 100)
    sim = backend.sim
    # A template for the population ahead, then one chunk to build the device-side reference.
    population = new_bodies(a.population, 1, tuple(a.modules))
    t0 = cpu()
    backend.prepare(population[:10], population, terrain)
    first = cpu() - t0
    out = {"backend": name, "env": env, "template_nodes": sim.template.n_nodes, "template_geoms": sim.template.n_geoms,
           "first_prepare_s": first}
    for chunk in (10, 100):
        # New bodies that fit (checked on copies: what prepare computes stays uncomputed);
        # --repeats sets of them, the median reported (this machine's speed moves between runs).
        per_body = []
        for r in range(a.repeats):
            fresh = [b for b in new_bodies(4 * a.bodies, 3 + chunk + 1000 * r, tuple(a.modules)) if sim.fits(b.copy())][: a.bodies]
            t0 = cpu()
            for s in range(0, len(fresh), chunk):
                backend.prepare(fresh[s : s + chunk], (), terrain)
            per_body.append((cpu() - t0) / len(fresh) * 1e3)
        out[f"written_ms_per_body_chunk{chunk}"] = float(np.median(per_body))
        out[f"written_ms_per_body_chunk{chunk}_all"] = per_body
    oracle = fresh[: max(10, a.bodies // 5)]
    t0 = cpu()
    sim.host_batch(oracle, terrain, compiled=True)
    out["compiled_ms_per_body"] = (cpu() - t0) / len(oracle) * 1e3
    out["bodies"] = len(fresh)
    backend.close()
    # Growth with --live rows in flight (bodies prepared already: their arrays are kept), on
    # --repeats fresh backends (one growth each; the median reported, as for prepare).
    growths = [growth(name, terrain, a, population, seed=4 + 100 * r) for r in range(a.repeats)]
    middle = sorted(growths, key=lambda g: g["growth_s"])[len(growths) // 2]
    out.update(middle, growth_s_all=[g["growth_s"] for g in growths])
    return out


def growth(name: str, terrain, a, population, seed: int) -> dict:
    """One template growth with --live rows in flight: a body that does not fit, prepared with
    the live bodies as context (`fit`: the union with their look-ahead), then the rewrite of
    every live row into the new template, as the next step's submit does it."""
    backend = make_backend(name, terrain, 100)
    sim = backend.sim
    backend.prepare(population[:10], population, terrain)
    live = [b for b in new_bodies(2 * a.live, seed, tuple(a.modules)) if sim.fits(b)][: a.live]
    handles = [backend.prepare(live[s : s + 10], (), terrain) for s in range(0, len(live), 10)]
    big = next(b for b in new_bodies(200, 9, (28, 30)) if not sim.fits(b))
    growths = sim.template_growths
    t0 = cpu()
    backend.prepare([big], live, terrain)
    t1 = cpu()
    backend._refresh(handles)  # as the next step's submit does
    t2 = cpu()
    assert sim.template_growths == growths + 1
    out = dict(live_rows=len(live), growth_fit_s=t1 - t0, growth_rewrite_s=t2 - t1, growth_s=t2 - t0, grown_template_nodes=sim.template.n_nodes)
    backend.close()
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backends", default="warp-device,warp,mjx-device,mjx",
                   help="warp, mjx, and warp-device, mjx-device (as on a GPU: what mj_setConst derives, derived on the device)")
    p.add_argument("--envs", default="hills,flat")
    p.add_argument("--bodies", type=int, default=200, help="new bodies timed per chunk size (default 200)")
    p.add_argument("--repeats", type=int, default=3, help="sets of new bodies per chunk size; the median is reported (default 3)")
    p.add_argument("--population", type=int, default=500, help="bodies the template is grown for first (default 500)")
    p.add_argument("--live", type=int, default=900, help="live rows at the growth (default 900)")
    p.add_argument("--modules", type=int, nargs=2, default=(5, 25), help="module count range of new bodies (default 5 25)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "prepare-cpu.json")
    a = p.parse_args()
    rows = []
    for name in a.backends.split(","):
        for env in a.envs.split(","):
            r = measure(name.strip(), env.strip(), a)
            rows.append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)
            write_json(a.out, {"machine": platform.node(), "processor": platform.processor(), "python": platform.python_version(),
                               "date": time.strftime("%Y-%m-%d %H:%M"), "argv": sys.argv[1:], "rows": rows})
    print("\n| backend | terrain | template nodes / geoms | prepare, written: ms per body (chunks of 10 / 100) | compiled (before) ms per body | "
          "growth with live rows: fit s + rewrite s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['backend']} | {r['env']} | {r['template_nodes']} / {r['template_geoms']} | {r['written_ms_per_body_chunk10']:.3f} / "
              f"{r['written_ms_per_body_chunk100']:.3f} | {r['compiled_ms_per_body']:.1f} | {r['live_rows']}: {r['growth_fit_s']:.3f} + "
              f"{r['growth_rewrite_s']:.3f} = {r['growth_s']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
