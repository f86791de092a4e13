"""A study's wall time: groups in sequence versus one stream (issue 12).

Measures, for each backend given, the pieces of one step of either schedule at the batch
sizes that schedule actually has, then projects the study's wall time by replaying both
schedules step by step with those figures.

Groups in sequence (`mjxevo.study --schedule groups`): a group = one terrain and budget,
its 15 runs in lockstep, every step one rollout of 150 bodies (`evaluate` on one handle);
the 6 groups one after another.  One stream (`mjxevo.study`, the default): all 90 runs,
every step one `evaluate_many` of every run's pending chunk (900 bodies while every run
is in flight, 600 once the B=1 runs finished, 300 for the B=50 runs' last stretch, several
times that during generation 0).

Measured (best of --reps after a warm-up call, which also compiles):
  * sim: one step's rollout at those batches (`--duration` simulated seconds; scaled to
    the study's 30 s: steps are sequential physics steps, latency and work both scale);
    MJX on the stream's bucketed sizes;
  * learn: BO propose + tell per step for a chunk of 10 (the stream: one state per run)
    and of 150 (a lockstep group), random (B=1) and GP-UCB phases;
  * host per generation of one run: EA offspring, preparing its 10 bodies, recording the
    generation, the database transaction and the checkpoint (the stream writes the last
    two on a background thread: a step costs max(main thread, writer));
  * identity: the stream's mixed rollout against each handle evaluated on its own, and
    (MuJoCo C) against the groups' lockstep rollout of the same bodies.

    python bench/bench_stream.py --backends mujoco --out bench/stream-cpu.json
    python bench/bench_stream.py --backends mjx,mujoco --workers 16 --out /tmp/out/stream-gpu.json   # GPU host

Prints tables and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo import run as R  # noqa: E402
from mjxevo import study as S  # noqa: E402
from mjxevo.stream import make_stream_backends  # noqa: E402

STUDY_DURATION = 30.0  # s per evaluation in the study; measured sims are scaled to it
SHORT_DURATION = 0.05  # one control tick: what a step costs besides simulating


def _best(fn, reps: int) -> tuple[float, float, object]:
    """(first call s, best of reps s, last result)."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return first, min(times), out


def plan(study: Path, seeds: str | None, duration: float, backend: str, workers: int | None = None) -> list[R.RunConfig]:
    data = S.load_study(study)
    if seeds is not None:
        data["seeds"] = seeds
    data["duration"] = duration
    data["backend"] = backend
    configs = [cfg for g in S.plan_study(data, str(study)) for cfg in g.runs]
    if backend == "hybrid":  # the split the stream would calibrate for its width (groups get the same)
        from mjxevo.stream import resolve_stream_backends

        configs = resolve_stream_backends(configs, workers=workers, quiet=False)
    return configs


def initial_bodies(cfg: R.RunConfig) -> list:
    from mjxevo.evolve import initial_population

    return initial_population(R.generation_rng(cfg.seed, 0), cfg.evolve.population, cfg.body, cfg.control.n_controllers)


# ---- measurements --------------------------------------------------------------------------------


def measure_sim(configs, workers, reps, log) -> dict:
    """Rollout seconds per step: lockstep groups of 150 per terrain, the stream's batches.

    Every case is warmed up (``first_s``: compiles included), then timed in ``reps``
    interleaved rounds (one call of each case per round: a shared machine's load hits all
    cases alike), ``s`` the best.  ``host_s``: the part of ``s`` that does not grow with the
    simulated duration, where it can be isolated (MJX: writing the step's rows into one
    device batch; see `scaled`)."""
    import jax

    from mjxevo import config as C
    from mjxevo.sim import SimSettings, make_backend

    out = {"groups": {}, "stream": {}, "identity": {}}
    bodies = {id(c): initial_bodies(c) for c in configs}
    rng = np.random.default_rng(0)
    x_of = {id(c): rng.random((c.evolve.offspring, 40)).astype(np.float32) for c in configs}
    cases = []  # (part, name, rows, call)
    # Groups: one backend per terrain, as run_group makes it (the settings of its first run).
    smallest = min(c.learn.budget for c in configs)
    group_backends, group_members = [], {}
    for env in sorted({c.terrain.name for c in configs}):
        members = group_members[env] = [c for c in configs if c.terrain.name == env and c.learn.budget == smallest]
        first = members[0]
        backend = make_backend(first.backend, SimSettings(first.body, first.terrain, C.physics_preset(first.physics), first.control, first.fitness),
                               batch_size=first.evolve.offspring * len(members), workers=workers, gpu_share=first.gpu_share)
        group_backends.append(backend)
        chunk = [b for c in members for b in bodies[id(c)][: c.evolve.offspring]]
        x = np.concatenate([x_of[id(c)] for c in members])
        t0 = time.perf_counter()
        handle = backend.prepare(chunk, [b for c in members for b in bodies[id(c)]])
        out["groups"][env] = {"batch": len(chunk), "host_s": 0.0, "prepare_s": time.perf_counter() - t0}
        cases.append(("groups", env, len(chunk), lambda backend=backend, handle=handle, x=x: backend.evaluate(handle, x)))  # device batch cached in the handle
    # The stream: one backend for every run (make_stream_backends), handles of 10 per run.
    backends = make_stream_backends(configs, workers=workers, quiet=True)
    stream_backend = backends[0]
    assert all(b is stream_backend for b in backends), "this study needs several stream backends; the bench assumes one"
    context = [b for c in configs for b in bodies[id(c)]]
    t0 = time.perf_counter()
    handles = {id(c): stream_backend.prepare(bodies[id(c)][: c.evolve.offspring], context, c.terrain) for c in configs}
    out["stream_prepare_s"] = time.perf_counter() - t0
    largest = max(c.learn.budget for c in configs)
    batches = {"all runs": configs, "B>1 runs": [c for c in configs if c.learn.budget > 1],
               f"B={largest} runs": [c for c in configs if c.learn.budget == largest]}
    buckets = getattr(stream_backend, "buckets", None)
    if buckets:  # MJX: every bucket the stream can pad to (steps of fewer bodies use the smaller ones)
        for size in buckets[:-1]:
            batches[f"{size // configs[0].evolve.offspring} runs"] = configs[: max(1, size // configs[0].evolve.offspring)]
    requests_of = {name: [(handles[id(c)], x_of[id(c)]) for c in members] for name, members in batches.items()}
    for name, requests in requests_of.items():
        cases.append(("stream", name, sum(len(x) for _, x in requests), lambda requests=requests: stream_backend.evaluate_many(requests)))
    c0 = [b.compiles for b in group_backends] + [stream_backend.compiles]
    results = {}
    for part, name, rows, call in cases:
        t0 = time.perf_counter()
        results[(part, name)] = call()
        out[part].setdefault(name, {})
        out[part][name].update(batch=rows, first_s=time.perf_counter() - t0, s=np.inf)
    out["group_compiles"] = sum(b.compiles for b in group_backends) - sum(c0[:-1]) if group_backends else 0
    out["stream_compiles"] = stream_backend.compiles - c0[-1]
    for _ in range(reps):
        for part, name, rows, call in cases:
            t0 = time.perf_counter()
            call()
            out[part][name]["s"] = min(out[part][name]["s"], time.perf_counter() - t0)
    sim = getattr(stream_backend, "sim", None)
    for name, requests in requests_of.items():
        entry, rows = out["stream"][name], out["stream"][name]["batch"]
        entry["bucket"] = next((b for b in buckets if b >= rows), None) if buckets else None
        entry["host_s"] = 0.0
        if sim is not None and hasattr(sim, "device_batch") and buckets and rows <= buckets[-1]:  # template backends: the step's rows into one batch
            parts = [h.host for h, _ in requests if h.host is not None]
            # MJX: concatenated and put on the device; MuJoCo Warp: concatenated on the host
            # (written into the program's arrays at the start of its rollout, timed there).
            entry["host_s"] = min(entry["s"], _best(lambda: jax.block_until_ready(getattr(sim.device_batch(parts, entry["bucket"]), "model", 0)), reps + 3)[1])
    for part, name, rows, _ in cases:
        v = out[part][name]
        log(f"  {part} {name}: {rows} bodies, {v['s']:.3f} s per step (host part {v['host_s']:.3f} s; first {v['first_s']:.1f} s)")
    # Identity: each handle alone (as a run alone) against the mixed step; and against the groups.
    all_results = dict(zip((id(c) for c in configs), results[("stream", "all runs")]))
    alone = configs[:: max(1, len(configs) // 6)]
    d_alone = max(float(np.abs(stream_backend.evaluate(handles[id(c)], x_of[id(c)])[0] - all_results[id(c)][0]).max()) for c in alone)
    d_groups = 0.0
    for env, members in group_members.items():
        f = results[("groups", env)][0]
        for k, c in enumerate(members):
            d_groups = max(d_groups, float(np.abs(f[k * c.evolve.offspring : (k + 1) * c.evolve.offspring] - all_results[id(c)][0]).max()))
    out["identity"] = {"max_abs_fitness_diff_stream_vs_handle_alone": d_alone, "handles_checked": len(alone),
                       "max_abs_fitness_diff_stream_vs_groups": d_groups,
                       "group_bodies_checked": sum(c.evolve.offspring for m in group_members.values() for c in m)}
    log(f"  identity: stream vs each handle alone max |dfitness| = {d_alone:.3g}; stream vs groups = {d_groups:.3g}")
    out["fallback_bodies"] = int(getattr(stream_backend, "fallback_bodies", 0))
    for b in group_backends:
        b.close()
    out["_backend"] = stream_backend
    return out


def scaled(entry: dict, duration: float, short: dict | None) -> float:
    """Seconds per step with the study's 30-s evaluations.

    With a second measurement at a very short duration (``short``, MuJoCo C: cheap, no
    compiles), linear in the simulated time through both points; else the part that
    grows with it (``s - host_s``) scaled, the host part as measured."""
    if short is not None:  # (never below the measured step: noise on a shared machine can tilt the line)
        d0 = short["duration"]
        return max(entry["s"], short["s"] + (entry["s"] - short["s"]) * (STUDY_DURATION - d0) / (duration - d0))
    return (entry["s"] - entry["host_s"]) * STUDY_DURATION / duration + entry["host_s"]


def measure_learn(sizes: list[int], reps: int) -> dict:
    """BO propose + tell per step for chunks of these sizes (the stream's 10, a lockstep
    group's 150); random (B=1) and UCB (B=30, 15 samples seen)."""
    import jax
    import jax.numpy as jnp

    from mjxevo.config import LearnConfig
    from mjxevo.learn import bo
    from mjxevo.lifetime import D_MAX, bo_config

    out = {}
    rng = np.random.default_rng(0)
    for size in sizes:
        dims = rng.integers(1, 9, size) * 5
        mask = jnp.asarray(np.arange(D_MAX)[None] < dims[:, None])
        keys = jnp.asarray(np.stack([np.asarray(jax.random.PRNGKey(i)) for i in range(size)]))
        for kind, budget, seen in (("random", 1, 0), ("ucb", 30, 15)):
            config = bo_config(LearnConfig(budget=budget))
            state = bo.init_from_keys(keys, mask, config)
            for _ in range(seen):
                x = bo.propose_jit(state, config)
                state = bo.tell_jit(state, x, jnp.asarray(rng.random(size), state.y.dtype))
            f = jnp.asarray(rng.random(size), state.y.dtype)

            def one_step():
                x = np.asarray(bo.propose_jit(state, config))
                return jax.block_until_ready(bo.tell_jit(state, x, f))

            first, best, _ = _best(one_step, reps + 2)
            out[f"{kind}_{size}"] = best
    return out


def measure_host_generation(configs, backend, reps: int) -> dict:
    """Host seconds of one run's generation (10 offspring), per budget of the study: a real
    run folder, generation 0 committed first, then ``reps`` + 1 generations (median of all
    but the first)."""
    from mjxevo.lifetime import BodyOutcome

    out = {}
    rng = np.random.default_rng(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-stream-"))
    for budget in sorted({c.learn.budget for c in configs}):
        cfg = next(c for c in configs if c.learn.budget == budget)
        state = R.RunState(cfg, tmp / f"b{budget}", resume=False, resolved_backend=backend.name)
        parts = {"plan": [], "prepare": [], "record": [], "transaction": [], "checkpoint": []}
        for g in range(reps + 2):
            context = [m.body for m in state.population]
            t0 = time.perf_counter()
            p = R.plan_generation(state)
            t1 = time.perf_counter()
            if g:
                backend.prepare(p.bodies, context, cfg.terrain)
            t2 = time.perf_counter()
            dims = [b.learn_dimension(5) for b in p.bodies]
            outs = [BodyOutcome(float(rng.random()), rng.random(d), rng.random((budget, d)), rng.random(budget), 0) for d in dims]
            t2b = time.perf_counter()
            rec = R.record_generation(state, p, outs, backend.name)
            t3 = time.perf_counter()
            state.db.commit_generation(rec.generation, rec.rows, rec.population_ids, rec.stats, {"wall_s": 0.0, "evals_per_s": 0.0, "compiles": 0})
            t4 = time.perf_counter()
            R.save_checkpoint(state.checkpoint_dir, rec.generation, R.backend_state(backend, rec.generation))
            t5 = time.perf_counter()
            if g >= 2:  # generation 0 is the initial population; generation 1 warms up
                for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2b, t4 - t3, t5 - t4)):
                    parts[k].append(v)
        state.db.close()
        out[budget] = {k: float(np.median(v)) for k, v in parts.items()}
    return out


# ---- the two schedules, replayed ------------------------------------------------------------------


def _bo_kind(budget: int, step_in_generation: int) -> str | None:
    """Which learner work a step of a chunk costs: random (B=1), the LHS design (no GP), UCB."""
    if budget == 1:
        return "random"
    return "design" if step_in_generation < max(1, budget // 10) else "ucb"


def project(configs, sim: dict, learn: dict, host: dict, backend) -> dict:
    """Projected wall time (h) of the study with the paper's 30-s evaluations (``s30`` of
    each sim entry), both schedules replayed step by step."""
    bo_s = {"random": lambda n: learn[f"random_{n}"], "design": lambda n: learn[f"random_{n}"], "ucb": lambda n: learn[f"ucb_{n}"]}
    key = lambda c: (c.terrain.name, c.learn.budget, c.generations, c.evolve.population, c.evolve.offspring)  # noqa: E731
    kinds = sorted({key(c) for c in configs})
    count = {k: sum(1 for c in configs if key(c) == k) for k in kinds}

    # Groups in sequence: run_group, one chunk of offspring x runs per BO step, checkpoints
    # and transactions in the main thread.
    groups = {}
    for k in kinds:
        env, budget, generations, population, offspring = k
        n = count[k]
        width = offspring * n
        gen0_chunks = -(-population * n // width)
        sim_step = sim["groups"][env]["s30"]
        h = host[budget]
        per_gen_host = n * (h["plan"] + h["record"] + h["transaction"] + h["checkpoint"])
        seconds = 0.0
        for g in range(generations + 1):
            chunks = gen0_chunks if g == 0 else 1
            seconds += chunks * sum(sim_step + bo_s[_bo_kind(budget, s)](width) for s in range(budget))
            seconds += per_gen_host + chunks * h["prepare"] * width / offspring  # prepare grows with bodies
        steady = sim_step + np.mean([bo_s[_bo_kind(budget, s)](width) for s in range(budget)]) + (per_gen_host + h["prepare"] * width / offspring) / budget
        groups[f"{env}-b{budget}"] = {"steps": (gen0_chunks + generations) * budget, "hours": seconds / 3600, "steady_s_per_step": float(steady), "width": width}

    # One stream: the run types (runs of one type move together) advanced step by step.
    buckets = getattr(backend, "buckets", None)
    points = sorted((v["batch"], v["s30"]) for v in sim["stream"].values())
    if buckets:  # MJX: rollouts of the largest bucket, the last padded up to the smallest bucket that holds it
        per_bucket: dict[int, float] = {}
        for rows, t in points:
            b = next(b for b in buckets if b >= rows)
            per_bucket[b] = min(t, per_bucket.get(b, np.inf))

        def stream_sim(rows: int) -> float:
            full, rest = divmod(rows, buckets[-1])
            b = next(b for b in buckets if b >= rest)
            return full * per_bucket[buckets[-1]] + (per_bucket.get(b, per_bucket[buckets[-1]]) if rest else 0.0)
    else:  # MuJoCo C: a step's time grows with its bodies: linear through the measured points
        xs, ys = zip(*points)
        slope, icpt = np.polyfit(xs, ys, 1) if len(xs) > 1 else (ys[0] / xs[0], 0.0)

        def stream_sim(rows: int) -> float:
            return max(0.0, icpt + slope * rows) if rows else 0.0

    live = {k: {"gen": 0, "step": 0} for k in kinds}
    steps, seconds, writer_total = 0, 0.0, 0.0
    phases: dict[int, int] = {}
    phase_s: dict[int, float] = {}
    while live:
        rows, main, writer = 0, 0.0, 0.0
        for k, st in live.items():
            env, budget, generations, population, offspring = k
            n = count[k]
            chunks = (-(-population // offspring) if st["gen"] == 0 else 1) * n
            if st["step"] == 0:  # a generation starts: EA + preparing its chunks
                main += n * host[budget]["plan"] + chunks * host[budget]["prepare"]
            rows += chunks * offspring
            main += chunks * bo_s[_bo_kind(budget, st["step"])](10)
        for k in list(live):
            st, budget, generations = live[k], k[1], k[2]
            st["step"] += 1
            if st["step"] == budget:  # committed: recorded in the main thread, written by the writer
                main += count[k] * host[budget]["record"]
                writer += count[k] * (host[budget]["transaction"] + host[budget]["checkpoint"])
                st["gen"], st["step"] = st["gen"] + 1, 0
                if st["gen"] > generations:
                    del live[k]
        step_s = max(stream_sim(rows) + main, writer)
        seconds += step_s
        writer_total += writer
        steps += 1
        phases[rows] = phases.get(rows, 0) + 1
        phase_s[rows] = phase_s.get(rows, 0.0) + step_s
    seq = sum(g["hours"] for g in groups.values())
    return {"groups": groups, "groups_hours": seq, "stream_hours": seconds / 3600, "stream_steps": steps,
            "stream_writer_hours": writer_total / 3600,
            "stream_steps_by_bodies": {str(k): v for k, v in sorted(phases.items(), key=lambda kv: -kv[1])[:6]},
            "stream_steady_s_per_step": {str(k): phase_s[k] / v for k, v in sorted(phases.items(), key=lambda kv: -kv[1])[:3]},
            "speedup": seq / max(seconds / 3600, 1e-12)}


# ---- driver ---------------------------------------------------------------------------------------


def bench_backend(name: str, a, log) -> dict:
    import jax

    t_start = time.perf_counter()
    configs = plan(a.study, a.seeds, a.duration, name, a.workers)
    log(f"[{name}] {len(configs)} runs of {a.study.name}, {a.duration} s per evaluation (scaled to {STUDY_DURATION:.0f} s)")
    sim = measure_sim(configs, a.workers, a.reps, log)
    backend = sim.pop("_backend")
    short = None
    if name == "mujoco":  # no compiles: a second, very short measurement separates the fixed cost per step
        log(f"[{name}] again at {SHORT_DURATION} s")
        short = measure_sim(plan(a.study, a.seeds, SHORT_DURATION, name), a.workers, a.reps, log)
        short.pop("_backend").close()
    for part in ("groups", "stream"):
        for k, v in sim[part].items():
            v["s30"] = scaled(v, a.duration, None if short is None else dict(short[part][k], duration=SHORT_DURATION))
    log(f"[{name}] learner steps")
    width = max(c.evolve.offspring for c in configs) * max(
        sum(1 for x in configs if (x.terrain.name, x.learn.budget) == (c.terrain.name, c.learn.budget)) for c in configs)
    learn = measure_learn(sorted({max(c.evolve.offspring for c in configs), width}), a.reps)
    log(f"[{name}] host work per generation")
    host = measure_host_generation(configs, backend, a.reps)
    proj = project(configs, sim, learn, host, backend)
    backend.close()
    return {"backend": name, "device": str(jax.devices()[0].device_kind) if name != "mujoco" else f"{os.cpu_count()} CPU cores",
            "jax_device": str(jax.devices()[0].device_kind), "workers": a.workers, "runs": len(configs), "duration": a.duration,
            "sim": sim, "learn_s_per_step": learn, "host_s_per_generation": {str(k): v for k, v in host.items()},
            "projection": proj, "bench_s": time.perf_counter() - t_start}


def print_tables(res: dict) -> None:
    print(f"\n## {res['backend']} ({res['device']}; JAX on {res['jax_device']}), {res['runs']} runs, "
          f"{res['duration']} s rollouts, projected to {STUDY_DURATION:.0f}-s evaluations")
    print("\n| schedule | bodies per step | s per step (measured) | host part s | s per step at 30 s | first call s |")
    print("|---|---|---|---|---|---|")
    for env, v in res["sim"]["groups"].items():
        print(f"| group {env} (lockstep) | {v['batch']} | {v['s']:.3f} | {v['host_s']:.3f} | {v['s30']:.2f} | {v['first_s']:.1f} |")
    for name, v in res["sim"]["stream"].items():
        bucket = f" (bucket {v['bucket']})" if v.get("bucket") else ""
        print(f"| stream, {name} | {v['batch']}{bucket} | {v['s']:.3f} | {v['host_s']:.3f} | {v['s30']:.2f} | {v['first_s']:.1f} |")
    ident = res["sim"]["identity"]
    print(f"\nidentity: max |dfitness| stream vs each handle alone {ident['max_abs_fitness_diff_stream_vs_handle_alone']:.3g} "
          f"({ident['handles_checked']} handles); stream vs groups {ident['max_abs_fitness_diff_stream_vs_groups']:.3g} "
          f"({ident['group_bodies_checked']} bodies); compiles during the stream's steps {res['sim']['stream_compiles']}, "
          f"fallback bodies {res['sim']['fallback_bodies']}")
    learn = res["learn_s_per_step"]
    sizes = sorted({int(k.split("_")[1]) for k in learn})
    print("\n| learner step (propose + tell) | " + " | ".join(f"chunk {n}" for n in sizes) + " |\n|---|" + "---|" * len(sizes))
    for kind in ("random", "ucb"):
        print(f"| {kind} | " + " | ".join(f"{learn[f'{kind}_{n}'] * 1e3:.1f} ms" for n in sizes) + " |")
    print("\n| budget | plan ms | prepare 10 bodies ms | record ms | transaction ms | checkpoint ms |\n|---|---|---|---|---|---|")
    for b, h in res["host_s_per_generation"].items():
        print(f"| {b} | {h['plan'] * 1e3:.1f} | {h['prepare'] * 1e3:.1f} | {h['record'] * 1e3:.1f} | {h['transaction'] * 1e3:.1f} | {h['checkpoint'] * 1e3:.1f} |")
    p = res["projection"]
    print("\n| projection (30-s evaluations) | sequential steps | steady s per step (all included) | hours |\n|---|---|---|---|")
    for g, v in p["groups"].items():
        print(f"| group {g} ({v['width']} bodies) | {v['steps']:,} | {v['steady_s_per_step']:.2f} | {v['hours']:.1f} |")
    print(f"| **groups in sequence** | {sum(v['steps'] for v in p['groups'].values()):,} | | **{p['groups_hours']:.1f}** |")
    for rows, t in p["stream_steady_s_per_step"].items():
        print(f"| stream while {rows} bodies per step | {p['stream_steps_by_bodies'][rows]:,} | {t:.2f} | |")
    print(f"| **one stream** | {p['stream_steps']:,} | | **{p['stream_hours']:.1f}** |")
    print(f"\nstream / groups: {p['speedup']:.2f}x faster; stream steps by bodies per step: {p['stream_steps_by_bodies']}; "
          f"background writer busy {p['stream_writer_hours']:.2f} h; bench took {res['bench_s']:.0f} s", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backends", default="mujoco", help="comma list of backends: mujoco, mjx (and any backend mjxevo.sim.make_backend knows)")
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--seeds", help="override the study's seeds (e.g. 0 for a third of the runs)")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per measured rollout (default 1)")
    p.add_argument("--reps", type=int, default=2, help="timed repetitions after the warm-up call (default 2)")
    p.add_argument("--workers", type=int, help="MuJoCo C worker processes (default all cores)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "stream.json")
    a = p.parse_args()
    results = []
    for name in a.backends.split(","):
        res = bench_backend(name.strip(), a, lambda msg: print(msg, file=sys.stderr, flush=True))
        print_tables(res)
        results.append(res)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"machine": platform.node(), "python": platform.python_version(), "argv": sys.argv[1:],
                                     "date": time.strftime("%Y-%m-%d %H:%M"), "results": results}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
