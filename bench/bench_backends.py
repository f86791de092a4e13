"""Per-step latency and 30-s evaluations/s of every simulator path, side by side, one command.

Rows are (impl, model, env, batch):
  impl    warp        mjxevo.sim.backends.warp_backend: MuJoCo Warp, one control tick (controller +
                      physics substeps) per captured CUDA graph
          warp-t10    the same with 10 ticks per graph          } padded hills, two batches:
          warp-sap    sweep-and-prune broadphase (not NXN)      } what graphs and
          warp-eager  every kernel launched from Python         } broadphase buy
          mjx-warp    mjx.put_model(m, impl="warp"): one FFI call per physics step in lax.scan
          mjx-jax     MJX's JAX implementation (mjxevo.sim.backends.mjx_backend), as shipped
          mujoco      MuJoCo C on all host cores (mjxevo.sim.backends.cpu pool), full 30-s evaluations;
                      a batch of B bodies takes ceil(B / cores) evaluation times
  model   padded      the batch cycles through --distinct random bodies in one template
          raw         one fixed (median) body in its own unpadded template, replicated
Every GPU row times a --duration rollout (controller included) after a first call that
compiles / captures; ms/step = rollout time / physics steps; evals30/s = batch / (the time
of one 30-s evaluation).  Each impl runs in its own process with a share of --time-box (what
one leaves goes to the next); a row predicted not to fit in what is left is skipped and
listed as skipped.  MuJoCo Warp compiles its kernels on first use (~90 s on a fresh H100/H200
for a hills body): --kernel-cache DIR (or WARP_CACHE_PATH) keeps them for the next call.

    python bench/bench_backends.py --out bench/backends.json --kernel-cache .carry/warp-cache

Prints a table and writes JSON (rewritten after every process).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from harness import first_and_best, write_json

ROOT = Path(__file__).resolve().parents[1]
IMPLS = ("warp", "mujoco", "mjx-warp", "mjx-jax")
# Share of the time box per process, in the order they run (unused time carries over).
SHARES = {"warp": 0.40, "mujoco": 0.06, "mjx-warp": 0.27, "mjx-jax": 0.27}
WARP_VARIANTS = {"warp-t10": dict(ticks_per_graph=10), "warp-sap": dict(broadphase="sap_tile"), "warp-eager": dict(capture=False)}


# ---- shared setup ------------------------------------------------------------------------


def _setup(a):
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from mjxevo.body import random_body
    from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, TerrainConfig

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_evolved_fidelity import preset  # registered presets and issue 14's candidates

    rng = np.random.default_rng(1)
    geometry = BodyConfig().geometry  # bodies the EA can make (none interpenetrate at rest)
    bodies = [random_body(rng, int(rng.integers(a.min_modules, a.max_modules + 1)), 4, geometry=geometry) for _ in range(a.distinct)]
    learned = rng.random((a.distinct, 40)).astype(np.float32)
    fixed = sorted(bodies, key=lambda b: b.n_modules)[len(bodies) // 2]
    physics = preset(a.physics)
    return dict(np=np, batches=a.batches.split(","), bodies=bodies, learned=learned, fixed=fixed, physics=physics, body=BodyConfig(), fit=FitnessConfig(),
                control=ControlConfig(duration=a.duration), terrain=lambda env: TerrainConfig(env))


def _plan(a, impl: str) -> list[tuple[str, str, str, int]]:
    """(impl, model, env, batch) in priority order: padded hills first, the variants last."""
    batches = [int(b) for b in a.batches.split(",")]
    order = [(m, e) for m in a.models.split(",") for e in a.envs.split(",")]
    order.sort(key=lambda me: (me[0] != "padded", me[1] != "hills"))
    rows = [(impl, m, e, b) for m, e in order for b in batches]
    if impl == "warp":
        middle = [b for b in (150, 900) if b in batches] or batches[:1]
        rows += [(v, "padded", "hills", b) for v in WARP_VARIANTS for b in middle]
    return rows


def _template_kwargs(model: str) -> dict:
    # raw: the body's own template, no headroom and no look-ahead (the unpadded MJX baseline)
    return {} if model == "padded" else dict(geom_headroom=0, geom_headroom_factor=1.0, lookahead_adds=0)


def _batch_bodies(s, model: str, batch: int):
    np = s["np"]
    if model == "raw":
        return [s["fixed"]] * batch, np.repeat(s["learned"][:1], batch, axis=0), [s["fixed"]]
    idx = np.arange(batch) % len(s["bodies"])
    return [s["bodies"][i] for i in idx], s["learned"][idx], s["bodies"]


# ---- one process per impl ----------------------------------------------------------------


def _warp_rows(s, impl, model, env, batch):
    from mjxevo.sim.backends.warp_backend import WarpSimulator

    extra = WARP_VARIANTS.get(impl, {})
    sim = WarpSimulator(s["body"], s["terrain"](env), s["physics"], s["control"], s["fit"], batch_size=batch, **_template_kwargs(model), **extra)
    bodies, learned, context = _batch_bodies(s, model, batch)
    sim.fit(context)
    stacked = sim.stack(bodies)
    out = {}

    def run():
        out["f"], out["bad"] = sim.rollout(stacked, learned)

    first, run_s = first_and_best(run, repeats=2)
    program = next(iter(sim._programs.values()))
    return dict(first_s=first, run_s=run_s, nodes=sim.template.n_nodes, geoms=sim.template.n_geoms, device=sim.device.name,
                nonfinite=int(out["bad"].sum()), overflow_worlds=int((sim.last_overflow != 0).sum()),
                naconmax=program.naconmax, njmax=program.njmax)


def _mjx_jax_rows(s, impl, model, env, batch):
    import jax

    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    sim = MjxSimulator(s["body"], s["terrain"](env), s["physics"], s["control"], s["fit"], batch_size=batch, **_template_kwargs(model))
    bodies, learned, context = _batch_bodies(s, model, batch)
    sim.fit(context)
    stacked = sim.stack(bodies)
    first, run_s = first_and_best(lambda: jax.block_until_ready(sim.rollout(stacked, learned)), repeats=2)
    return dict(first_s=first, run_s=run_s, nodes=sim.template.n_nodes, geoms=sim.template.n_geoms, device=str(jax.devices()[0].device_kind))


def _mjx_warp_rows(s, impl, model, env, batch):
    """MuJoCo Warp through MJX's FFI: the same template rows as the warp backend, stepped by
    jax.vmap(mjx.step, in_axes=(None, 0)) inside lax.scan (a control tick = controller in JAX
    + a fori_loop of physics steps)."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx

    from mjxevo.control import control_step, decode_genes
    from mjxevo.sim.backends.warp_backend import WarpSimulator, contact_capacity

    np = s["np"]
    # The host derives what mj_setConst derives (the rows go to MJX as they are, without a load's set_const).
    host = WarpSimulator(s["body"], s["terrain"](env), s["physics"], s["control"], s["fit"], batch_size=batch, derive_on_device=False,
                         **_template_kwargs(model))
    bodies, learned, context = _batch_bodies(s, model, batch)
    host.fit(context)
    stacked = host.stack(bodies)
    layout = host._layouts[host.template]
    ref = layout.reference  # the template's structure (its per-body fields are replaced below)
    ref.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)  # box-box by the primitive, as the warp backend
    mx = mjx.put_model(ref, impl="warp", batch_sizes={f: batch for f in layout.fields})
    public = {field.name for field in dataclasses.fields(mx)}
    for f in layout.fields:  # public mjx.Model fields, or MuJoCo Warp's own in _impl
        value = jnp.asarray(stacked.rows[f])
        if f in public and np.shape(getattr(mx, f)) == value.shape:
            mx = mx.replace(**{f: value})
        elif hasattr(mx._impl, f) and np.shape(getattr(mx._impl, f)) == value.shape:
            mx = mx.replace(_impl=mx._impl.replace(**{f: value}))
        else:
            raise RuntimeError(f"mjx-warp: no batched field {f} of shape {value.shape}")
    per_world = contact_capacity(s["physics"], int((ref.geom_bodyid > 0).sum()))
    d0 = mjx.make_data(ref, impl="warp", naconmax=per_world * batch, njmax=per_world * 4 + ref.njnt + ref.nv)
    control, jr = s["control"], s["body"].geometry.joint_range
    substeps = s["physics"].substeps(control.control_dt)
    n_h = stacked.set_slot.shape[1]

    @jax.jit
    def rollout(mx, d0, qpos0, x, set_slot, active, neighbours):
        genes = jax.vmap(lambda xi, slot, on: xi.reshape(-1, 5)[slot] * on[:, None])(x, set_slot, active)
        d = jax.vmap(lambda q: d0.replace(qpos=q))(qpos0)
        step = jax.vmap(mjx.step, in_axes=(None, 0))

        def tick(carry, _):
            d, phase = carry
            target, phase = jax.vmap(lambda p, t, g, nb: control_step(p, t, decode_genes(g, jnp), nb, control, jr, jnp))(phase, d.sensordata[:, :n_h], genes, neighbours)
            d = d.replace(ctrl=d.ctrl.at[:, 0::2].set(target * active))
            return (jax.lax.fori_loop(0, substeps, lambda _, d: step(mx, d), d), phase), None

        (d, _), _ = jax.lax.scan(tick, (d, jnp.zeros((x.shape[0], n_h))), None, length=control.control_steps)
        return d.qpos[:, 0] - qpos0[:, 0]

    args = (mx, d0, jnp.asarray(stacked.rows["qpos0"]), jnp.asarray(learned), jnp.asarray(stacked.set_slot),
            jnp.asarray(stacked.hinge_active), jnp.asarray(stacked.neighbours.astype(bool)))
    out = {}
    first, run_s = first_and_best(lambda: out.update(x=jax.block_until_ready(rollout(*args))), repeats=2)
    row = dict(first_s=first, run_s=run_s, nodes=host.template.n_nodes, geoms=host.template.n_geoms, device=str(jax.devices()[0].device_kind))
    if batch == min(int(b) for b in s["batches"]):  # the same bodies on the warp backend: both are MuJoCo Warp
        row["x_diff_vs_warp_m"] = np.abs(np.asarray(out["x"]) - host.rollout(stacked, learned)[0]).tolist()
    return row


def _mujoco_rows(s, a, deadline):
    """MuJoCo C: per (model, env) one timed map of 2 x workers full 30-s evaluations; then a row
    per batch (a BO step of B bodies costs ceil(B / workers) evaluation times)."""
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.config import ControlConfig
    from mjxevo.control import hinge_genes
    from mjxevo.sim.backends.cpu import CpuJob, CpuPool

    workers = a.cpu_workers or len(os.sched_getaffinity(0))
    control30 = ControlConfig(duration=30.0)
    with CpuPool(control30, s["fit"], s["body"].geometry.joint_range, workers=workers) as pool:
        for model in a.models.split(","):
            for env in a.envs.split(","):
                n = 2 * workers
                bodies, learned, _ = _batch_bodies(s, model, n)
                jobs = [CpuJob(body_to_mjcf(b, s["body"], s["terrain"](env), s["physics"]), hinge_genes(b, learned[i]), b.neighbour_matrix()) for i, b in enumerate(bodies)]
                if time.time() > deadline:
                    for batch in map(int, a.batches.split(",")):
                        yield dict(impl="mujoco", model=model, env=env, batch=batch, skipped="time box spent")
                    continue
                pool.map(jobs[:workers])  # start the workers, compile their first models
                t0 = time.perf_counter()
                pool.map(jobs)
                eval_s = (time.perf_counter() - t0) * workers / n  # one 30-s evaluation on one core
                for batch in map(int, a.batches.split(",")):
                    step_s = math.ceil(batch / workers) * eval_s
                    yield dict(impl="mujoco", model=model, env=env, batch=batch, run_s=step_s, workers=workers, eval30_s_per_core=eval_s,
                               device=f"{platform.processor() or platform.machine()} x{workers}",
                               ms_per_step=1e3 * step_s / (control30.control_steps * s["physics"].substeps(control30.control_dt)),
                               evals30_per_s=batch / step_s)


def child(a) -> None:
    impl = a.child
    deadline = time.time() + a.budget
    s = _setup(a)
    if impl == "mujoco":
        for row in _mujoco_rows(s, a, deadline):
            print("ROW " + json.dumps(row), flush=True)
        return
    if impl in ("warp", "mjx-warp"):
        import warp as wp

        if a.kernel_cache:
            wp.config.kernel_cache_dir = a.kernel_cache
        wp.init()
    fn = {"warp": _warp_rows, "mjx-warp": _mjx_warp_rows, "mjx-jax": _mjx_jax_rows}[impl]
    steps = s["control"].control_steps * s["physics"].substeps(s["control"].control_dt)
    scale = 30.0 / a.duration
    last = None  # (build seconds, seconds per step and world) of the previous row
    for name, model, env, batch in _plan(a, impl):
        row = dict(impl=name, model=model, env=env, batch=batch)
        if last is not None:
            predicted = last[0] + 4 * steps * last[1] * max(batch, 1)
            if time.time() + predicted > deadline:
                row["skipped"] = f"predicted {predicted:.0f} s, {max(0.0, deadline - time.time()):.0f} s left"
                print("ROW " + json.dumps(row), flush=True)
                continue
        try:
            row.update(fn(s, name, model, env, batch))
            row["compile_s"] = max(0.0, row.pop("first_s") - row["run_s"])
            row["ms_per_step"] = 1e3 * row["run_s"] / steps
            row["evals30_per_s"] = batch / (row["run_s"] * scale)
            last = (row["compile_s"], row["run_s"] / steps / batch)
        except Exception as e:  # e.g. out of device memory at the largest batches
            row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
        print("ROW " + json.dumps(row), flush=True)


# ---- the parent: processes, time box, table, JSON --------------------------------------------


def _print_row(r, vs_c):
    head = f"{r['impl']:10} {r['model']:6} {r['env']:5} {r['batch']:6d}"
    if "skipped" in r or "error" in r:
        print(f"{head}  {'skipped: ' + r['skipped'] if 'skipped' in r else 'error: ' + r['error']}", flush=True)
        return
    ratio = f"{vs_c:7.2f}" if vs_c else "       "
    extra = f" overflow {r['overflow_worlds']}" if r.get("overflow_worlds") else ""
    print(f"{head} {r.get('compile_s', 0.0):9.1f} {r['ms_per_step']:9.3f} {r['evals30_per_s']:10.1f} {ratio}  {r.get('device', '')}{extra}", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--impls", default=",".join(IMPLS), help=f"any of {', '.join(IMPLS)}")
    p.add_argument("--batches", default="10,50,150,900,4096")
    p.add_argument("--envs", default="flat,hills")
    p.add_argument("--models", default="padded,raw")
    p.add_argument("--physics", default=None, help="a preset of mjxevo.config or a candidate of bench_evolved_fidelity.py (default: the default preset)")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per timed GPU rollout")
    p.add_argument("--distinct", type=int, default=256)
    p.add_argument("--min-modules", type=int, default=5)
    p.add_argument("--max-modules", type=int, default=15)
    p.add_argument("--cpu-workers", type=int, default=0, help="MuJoCo C processes (0: every core)")
    p.add_argument("--time-box", type=float, default=450.0, help="seconds for the whole command")
    p.add_argument("--kernel-cache", default=os.environ.get("WARP_CACHE_PATH"), help="Warp kernel cache dir (default: WARP_CACHE_PATH or ~/.cache/warp)")
    p.add_argument("--jax-cache", default=None, help="JAX persistent compilation cache dir (optional)")
    p.add_argument("--out", type=Path, default=Path("bench/backends.json"))
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--budget", type=float, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.physics is None:
        sys.path.insert(0, str(ROOT))
        from mjxevo.config import DEFAULT_PHYSICS

        a.physics = DEFAULT_PHYSICS
    if a.child:
        child(a)
        return 0
    impls = a.impls.split(",")
    unknown = set(impls) - set(IMPLS)
    if unknown:
        p.error(f"--impls {','.join(sorted(unknown))}: allowed {', '.join(IMPLS)}")
    start = time.time()
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")  # JAX and Warp share the GPU
    if a.kernel_cache:
        env["WARP_CACHE_PATH"] = str(Path(a.kernel_cache).resolve())
    if a.jax_cache:
        env["JAX_COMPILATION_CACHE_DIR"] = str(Path(a.jax_cache).resolve())
    result = {"bench": "backends", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "argv": sys.argv[1:], "host": platform.node(),
              "cpu_count": len(os.sched_getaffinity(0)), "physics": a.physics, "duration_s": a.duration, "rows": []}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{'impl':10} {'model':6} {'env':5} {'batch':>6} {'compile s':>9} {'ms/step':>9} {'evals30/s':>10} {'vs C':>7}  device")
    shares = {i: SHARES[i] for i in impls}
    for i, impl in enumerate(impls):
        left = a.time_box - (time.time() - start)
        later = sum(shares[j] for j in impls[i + 1:])
        budget = max(0.0, left * shares[impl] / (shares[impl] + later)) if later else max(0.0, left)
        cmd = [sys.executable, __file__, "--child", impl, "--budget", str(max(budget - 15, 1.0))] + [
            x for k, v in vars(a).items() if k not in ("child", "budget", "out", "impls", "time_box") and v not in (None, "")
            for x in (f"--{k.replace('_', '-')}", str(v))]
        try:
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=max(budget, 5.0))
            out, err = done.stdout, done.stderr
            error = None if done.returncode == 0 else ((err or "").strip().splitlines() or ["failed"])[-1][:300]
        except subprocess.TimeoutExpired as e:
            out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            error = f"process killed at its {budget:.0f} s share of the time box"
        rows = [json.loads(line[4:]) for line in out.splitlines() if line.startswith("ROW ")]
        seen = {(r["impl"], r["model"], r["env"], r["batch"]) for r in rows}
        if error:
            rows.append(dict(impl=impl, model="-", env="-", batch=0, error=error))
        for name, model, env_name, batch in ([] if impl == "mujoco" else _plan(a, impl)):
            if (name, model, env_name, batch) not in seen:
                rows.append(dict(impl=name, model=model, env=env_name, batch=batch, skipped="not reached in the time box"))
        result["rows"].extend(rows)
        for row in rows:
            _print_row(row, _vs_c(result["rows"], row))
        write_json(a.out, result)
    # Ratios against MuJoCo C once every row is in.
    for row in result["rows"]:
        row["vs_mujoco"] = _vs_c(result["rows"], row)
    result["wall_s"] = time.time() - start
    write_json(a.out, result)
    print(f"\n{'impl':10} {'model':6} {'env':5} {'batch':>6} {'compile s':>9} {'ms/step':>9} {'evals30/s':>10} {'vs C':>7}  device")
    for row in sorted(result["rows"], key=lambda r: (r["model"], r["env"], r["batch"], r["impl"])):
        _print_row(row, row.get("vs_mujoco"))
    print(f"wrote {a.out} ({result['wall_s']:.0f} s)")
    return 0


def _vs_c(rows, row):
    if "evals30_per_s" not in row or row["impl"] == "mujoco":
        return None
    c = next((r for r in rows if r["impl"] == "mujoco" and r["model"] == row["model"] and r["env"] == row["env"] and r["batch"] == row["batch"] and "evals30_per_s" in r), None)
    return row["evals30_per_s"] / c["evals30_per_s"] if c else None


if __name__ == "__main__":
    sys.exit(main())
