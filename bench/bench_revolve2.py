"""CPU evaluations/s side by side with Revolve2 1.2.4, same machine, same process count.

* revolve2: ``bench/revolve2_side.py`` in Revolve2's own venv (it pins MuJoCo 2.3.7): N random
  V1 bodies (core + bricks + active hinges) with a random CPG brain, 30 s each on a flat
  plane, LocalSimulator(headless, num_simulators=P), standard batch parameters
  (1 ms RK4, control 20 Hz, state sampled at 5 Hz).
* mjxevo: random bodies of the same module count on the MuJoCo C backend (MujocoBackend,
  workers=P), 30 s each, with the ``reference`` preset (1 ms RK4, Newton 100/50 iterations:
  the same integrator, timestep, solver and control rate as Revolve2's standard parameters)
  and with the default preset.  The pool is warmed up first (one evaluate on other bodies),
  then ``prepare`` (MJCF) + ``evaluate`` (compile + simulate) is timed.

    python bench/bench_revolve2.py                       # ~2 min on 2 cores
    python bench/bench_revolve2.py --n-revolve2 8 --n-reference 8 --n-default 32 --out /tmp/r.json

Revolve2 venv, if missing:
    python3 -m venv /tmp/rv2 && /tmp/rv2/bin/pip install revolve2-modular-robot-simulation==1.2.4 \\
        revolve2-mujoco-simulator==1.2.4 revolve2-standards==1.2.4 revolve2-modular-robot==1.2.4 matplotlib
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo.body import random_body  # noqa: E402
from mjxevo.config import DEFAULT_PHYSICS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig, physics_preset  # noqa: E402
from mjxevo.sim import MujocoBackend, SimSettings  # noqa: E402
from harness import write_json  # noqa: E402  (bench/ on the path)

INSTALL_HINT = (
    "python3 -m venv /tmp/rv2 && /tmp/rv2/bin/pip install revolve2-modular-robot-simulation==1.2.4 "
    "revolve2-mujoco-simulator==1.2.4 revolve2-standards==1.2.4 revolve2-modular-robot==1.2.4 matplotlib"
)


def run_revolve2(python: str, n: int, processes: int, seconds: float, modules: int, seed: int) -> dict | None:
    if not Path(python).exists():
        print(f"[revolve2] {python} not found: skipping the Revolve2 side. Create it with:\n    {INSTALL_HINT}")
        return None
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = f.name
    cmd = [python, str(ROOT / "bench" / "revolve2_side.py"), "--n", str(n), "--processes", str(processes),
           "--seconds", str(int(seconds)), "--modules", str(modules), "--seed", str(seed), "--out", out]
    print("[revolve2]", " ".join(cmd), flush=True)
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        print(f"[revolve2] failed (rc {r.returncode}):\n{r.stdout}\n{r.stderr[-4000:]}")
        return None
    print(r.stdout.strip(), flush=True)
    res = json.loads(Path(out).read_text())
    os.unlink(out)
    res["command"] = " ".join(cmd)
    return res


def model_summary(xml: str) -> dict:
    import mujoco

    m = mujoco.MjModel.from_xml_string(xml)
    o = m.opt
    return dict(timestep=o.timestep, integrator=mujoco.mjtIntegrator(o.integrator).name, solver=mujoco.mjtSolver(o.solver).name,
                iterations=int(o.iterations), ls_iterations=int(o.ls_iterations), tolerance=o.tolerance,
                cone=mujoco.mjtCone(o.cone).name, nbody=m.nbody, ngeom=m.ngeom, njnt=m.njnt, nu=m.nu, nv=m.nv)


def run_mjxevo(preset: str, n: int, workers: int, seconds: float, modules: int, seed: int) -> dict:
    control = ControlConfig(duration=seconds)
    settings = SimSettings(BodyConfig(), TerrainConfig("flat"), physics_preset(preset), control, FitnessConfig())
    rng = np.random.default_rng(seed)
    geometry = BodyConfig().geometry  # bodies the EA could make (no interpenetration at rest)
    bodies = [random_body(rng, modules, geometry=geometry) for _ in range(n)]
    learned = rng.random((n, 40))
    warm = [random_body(np.random.default_rng(seed + 10_000 + i), modules, geometry=geometry) for i in range(workers)]
    be = MujocoBackend(settings, batch_size=n, workers=workers)
    try:
        t0 = time.perf_counter()
        be.evaluate(be.prepare(warm), rng.random((len(warm), 40)))  # pool start + worker imports: not timed
        warm_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        handle = be.prepare(bodies)
        prep_s = time.perf_counter() - t0
        fitness, bad = be.evaluate(handle, learned)
        wall = time.perf_counter() - t0
    finally:
        be.close()
    print(f"[mjxevo {preset}] {n} evals / {wall:.2f} s = {n / wall:.3f} evals/s", flush=True)
    return dict(
        system="mjxevo", physics=preset, n=n, processes=workers, simulated_seconds=seconds, wall_s=wall,
        evals_per_s=n / wall, s_per_eval_per_process=wall * workers / n, prepare_s=prep_s, warmup_s=warm_s,
        modules=[b.n_modules for b in bodies], hinges=[b.n_hinges for b in bodies],
        mean_fitness=float(np.mean(fitness)), nonfinite=int(np.sum(bad)),
        model_first_body=model_summary(handle[0][1]), control_dt=control.control_dt,
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--revolve2-python", default="/tmp/rv2/bin/python")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per evaluation")
    p.add_argument("--modules", type=int, default=10, help="modules per body, core included")
    p.add_argument("--n-revolve2", type=int, default=64)
    p.add_argument("--n-reference", type=int, default=64)
    p.add_argument("--n-default", type=int, default=512)
    p.add_argument("--also", default="", help="more presets timed like the default, e.g. fast:512,balanced:128 (preset:evaluations)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-revolve2", action="store_true")
    p.add_argument("--out", type=Path, default=Path("bench/revolve2.json"))
    a = p.parse_args()

    import mujoco

    t_start = time.perf_counter()
    rows = []
    load_before = os.getloadavg()
    rv = None if a.skip_revolve2 else run_revolve2(a.revolve2_python, a.n_revolve2, a.processes, a.seconds, a.modules, a.seed)
    if rv is not None:
        rv["physics"] = "standard (1 ms RK4)"
        rv["loadavg_after"] = os.getloadavg()
        rows.append(rv)
    presets = [("reference", a.n_reference)] + ([(DEFAULT_PHYSICS, a.n_default)] if DEFAULT_PHYSICS != "reference" else [])
    presets += [(name, int(n)) for name, n in (item.split(":") for item in a.also.split(",") if item)]
    for preset, n in presets:
        if n > 0:
            rows.append(run_mjxevo(preset, n, a.processes, a.seconds, a.modules, a.seed) | dict(loadavg_after=os.getloadavg()))

    base = rv["evals_per_s"] if rv is not None else None
    for r in rows:
        r["speedup_vs_revolve2"] = (r["evals_per_s"] / base) if base else None
    hdr = f"{'system':<10} {'physics':<20} {'proc':>4} {'evals':>5} {'wall s':>8} {'evals/s':>8} {'s/eval/proc':>11} {'vs Revolve2':>11}"
    print()
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        label = r["physics"] if r["system"] == "revolve2" else r["physics"] + (" (default)" if r["physics"] == DEFAULT_PHYSICS else "")
        sp = f"{r['speedup_vs_revolve2']:.2f}x" if r["speedup_vs_revolve2"] else "-"
        print(f"{r['system']:<10} {label:<20} {r['processes']:>4} {r['n']:>5} {r['wall_s']:>8.2f} {r['evals_per_s']:>8.3f} "
              f"{r['s_per_eval_per_process']:>11.3f} {sp:>11}")

    out = dict(
        machine=dict(cpu_count=os.cpu_count(), affinity=len(os.sched_getaffinity(0)), platform=platform.platform(),
                     processor=platform.processor(), python=platform.python_version()),
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        versions=dict(mjxevo_mujoco=mujoco.__version__, revolve2=rv["revolve2_version"] if rv else None,
                      revolve2_mujoco=rv["mujoco_version"] if rv else None),
        default_physics=DEFAULT_PHYSICS,
        command=" ".join([Path(sys.executable).name] + sys.argv),
        total_wall_s=time.perf_counter() - t_start,
        loadavg_before=load_before,  # other work on the machine skews every row; see rows[*].loadavg_after
        rows=rows,
    )
    write_json(a.out, out)
    print(f"\nwrote {a.out} (total {out['total_wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
