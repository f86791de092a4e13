"""A study's wall time: groups in sequence versus one stream (issues 12 and 19).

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
    template backends on the stream's bucketed sizes.  With ``--gpu-figures FILE`` the
    rollouts are not measured here: they come from FILE (a bench_stream JSON measured on a
    GPU, its ``sim`` entries of the backend named by ``--gpu-backend``);
  * learn: BO propose + tell per step for a chunk of 10 (the stream: one state per run)
    and of 150 (a lockstep group), random (B=1) and GP-UCB phases (with ``--gpu-figures``
    taken from FILE, and the chunk of 10 also measured here, for reference);
  * host work, measured here on the backend named (warp: Warp's CPU device; its host side
    is the GPU host's), with real runs (`run.RunState`, real EA offspring):
      - per run that starts a generation: planning (EA; generation 0: the initial
        population), preparing its chunks of 10 bodies (`backend.prepare`), starting each
        chunk's learner (`lifetime.chunk_learning`: the BO state and its first proposal);
      - per run that commits: recording (`run.record_generation` + `run.backend_state`);
      - per step: joining the step's template rows into its rollouts (`device_batch`, the
        part of the GPU figures' rollout that is host work: taken out of the rollout and
        counted here instead);
      - template growths: the first (over every initial population) and one forced later,
        with the rewrite of 900 live rows it causes (`_current`); the template budget
        (``max_templates``) bounds how many a study can have;
      - the background writer: the database transaction and the checkpoint per commit (the
        stream writes them on its own thread: a step costs max(main thread, writer));
  * identity (when rollouts are measured): the stream's mixed rollout against each handle
    evaluated on its own, and against the groups' lockstep rollout of the same bodies.

The stream's schedule, replayed (`project_stream`), with ``--overlap on`` (the default
prints both): a run whose generation commits at step k, *if it has slack*, plans and
prepares its next generation during step k+1's rollout (off the critical path; a step
costs max(0, that host work - its rollout) extra) and its chunks join step k+2; a run
without slack starts before step k+1's launch (its plan + prepare on the critical path)
and joins step k+1, as every run does with ``--overlap off``.  Slack: the run's remaining
sequential steps, counting one extra step for each of its remaining generations, stay
within the longest remaining chain among the live runs (each run's remaining steps at the
immediate schedule); when only deferred runs are left they start at once.  The host work
beside a step hides under its rollouts where the backend's launches overlap (MJX, MuJoCo C),
under its last rollout alone on MuJoCo Warp (`submit` waits for each rollout before it
launches the next).  The learner (propose + tell per chunk per step), recording, the
step's batch and template rewrites stay on the critical path in both (`mjxevo.stream`).

The host part on the critical path, per phase (bodies per step), is reported with the
rollout seconds and their ratio.  ``--seeds`` measures on a subset of the runs (e.g. 0:
18 of paper.toml's 90) to keep it short; the projection always replays every run of each
``--study`` with those figures (costs per run, chunk and step; the first template growth
scaled to the study's initial bodies; rollouts at the study's own batch sizes, built from
the measured runs' handles where the subset has fewer).

    python bench/bench_stream.py --backends mujoco --out bench/stream-cpu.json
    python bench/bench_stream.py --backends warp,mujoco --workers 16 --out /tmp/out/stream-gpu.json   # GPU host
    WARP_CACHE_PATH=/tmp/warp-cache nice -n 5 python bench/bench_stream.py --backends warp --seeds 0 --reps 1 \
        --gpu-figures bench/gpu/stream-h200-2026-12-16.json --out bench/stream-host-cpu.json   # CPU host, GPU rollouts
    python bench/bench_stream.py --replay bench/stream-host-cpu-session6.json --out bench/stream-replay-paper10.json   # re-project only

Prints tables and writes JSON.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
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
from harness import write_json  # noqa: E402  (bench/ on the path)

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
        from mjxevo.run.backends import stream_configs

        configs = stream_configs(configs, workers=workers, quiet=False)
    return configs


def initial_bodies(cfg: R.RunConfig) -> list:
    from mjxevo.evolve import initial_population

    return initial_population(R.generation_rng(cfg.seed, 0), cfg.evolve.population, cfg.body, cfg.control.n_controllers)


def stand_ins(full: list, measured: list) -> list:
    """For each run of the study, the measured run that stands in for it: the same terrain,
    budget and controller count (a --seeds subset has one per seed), else the same terrain
    and budget, else the same budget."""
    mine = {id(m) for m in measured}

    def pick(c):
        if id(c) in mine:
            return c
        for key in (lambda x: (x.terrain.name, x.learn.budget, x.control.n_controllers), lambda x: (x.terrain.name, x.learn.budget),
                    lambda x: x.learn.budget):
            same = [m for m in measured if key(m) == key(c)]
            if same:
                return same[c.seed % len(same)]
        raise ValueError(f"no measured run with budget {c.learn.budget}")

    return [pick(c) for c in full]


# ---- measurements --------------------------------------------------------------------------------


def measure_sim(full, measured, workers, reps, log) -> dict:
    """Rollout seconds per step: lockstep groups of 150 per terrain, the stream's batches
    (the study's own sizes: the runs of ``full``, each evaluated as the bodies of its
    stand-in among the ``measured`` runs).

    Every case is warmed up (``first_s``: compiles included), then timed in ``reps``
    interleaved rounds (one call of each case per round: a shared machine's load hits all
    cases alike), ``s`` the best.  ``host_s``: the part of ``s`` that does not grow with the
    simulated duration, where it can be isolated (template backends: joining the step's
    rows into one batch; see `scaled`)."""
    import jax

    from mjxevo import config as C
    from mjxevo.sim import SimSettings, make_backend

    out = {"groups": {}, "stream": {}, "identity": {}}
    bodies = {id(c): initial_bodies(c) for c in measured}
    of = stand_ins(full, measured)
    rng = np.random.default_rng(0)
    x_of = [rng.random((c.evolve.offspring, 40)).astype(np.float32) for c in full]
    cases = []  # (part, name, rows, call)
    # Groups: one backend per terrain, as run_group makes it (the settings of its first run).
    smallest = min(c.learn.budget for c in full)
    group_backends, group_members = [], {}
    for env in sorted({c.terrain.name for c in full}):
        members = group_members[env] = [i for i, c in enumerate(full) if c.terrain.name == env and c.learn.budget == smallest]
        first = full[members[0]]
        backend = make_backend(first.backend, SimSettings(first.body, first.terrain, C.physics_preset(first.physics), first.control, first.fitness),
                               batch_size=first.evolve.offspring * len(members), workers=workers, gpu_share=first.gpu_share)
        group_backends.append(backend)
        chunk = [b for i in members for b in bodies[id(of[i])][: full[i].evolve.offspring]]
        x = np.concatenate([x_of[i] for i in members])
        t0 = time.perf_counter()
        handle = backend.prepare(chunk, [b for i in members for b in bodies[id(of[i])]])
        out["groups"][env] = {"batch": len(chunk), "host_s": 0.0, "prepare_s": time.perf_counter() - t0}
        cases.append(("groups", env, len(chunk), lambda backend=backend, handle=handle, x=x: backend.evaluate(handle, x)))  # device batch cached in the handle
    # The stream: one backend for every run (make_stream_backends), handles of 10 per measured run.
    backends = make_stream_backends(full, workers=workers, quiet=True)
    stream_backend = backends[0]
    assert all(b is stream_backend for b in backends), "this study needs several stream backends; the bench assumes one"
    context = [b for c in measured for b in bodies[id(c)]]
    t0 = time.perf_counter()
    handles = {id(c): stream_backend.prepare(bodies[id(c)][: c.evolve.offspring], context, c.terrain) for c in measured}
    out["stream_prepare_s"] = time.perf_counter() - t0
    largest = max(c.learn.budget for c in full)
    batches = {"all runs": list(range(len(full))), "B>1 runs": [i for i, c in enumerate(full) if c.learn.budget > 1],
               f"B={largest} runs": [i for i, c in enumerate(full) if c.learn.budget == largest]}
    buckets = getattr(stream_backend, "buckets", None)
    if buckets:  # template backends: every bucket the stream can pad to (steps of fewer bodies use the smaller ones)
        # (Buckets above every run's offspring are generation 0's, more rows than the runs' handles hold: not measured here.)
        for size in buckets[:-1]:
            runs = size // full[0].evolve.offspring
            if runs <= len(full):
                batches[f"{runs} runs"] = list(range(max(1, runs)))
    requests_of = {name: [(handles[id(of[i])], x_of[i]) for i in members] for name, members in batches.items()}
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
    all_results = results[("stream", "all runs")]
    alone = list(range(0, len(full), max(1, len(full) // 6)))
    d_alone = max(float(np.abs(stream_backend.evaluate(handles[id(of[i])], x_of[i])[0] - all_results[i][0]).max()) for i in alone)
    d_groups = 0.0
    for env, members in group_members.items():
        f = results[("groups", env)][0]
        for k, i in enumerate(members):
            n = full[i].evolve.offspring
            d_groups = max(d_groups, float(np.abs(f[k * n : (k + 1) * n] - all_results[i][0]).max()))
    out["identity"] = {"max_abs_fitness_diff_stream_vs_handle_alone": d_alone, "handles_checked": len(alone),
                       "max_abs_fitness_diff_stream_vs_groups": d_groups,
                       "group_bodies_checked": sum(full[i].evolve.offspring for m in group_members.values() for i in m)}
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
    group's 150); random (B=1) and UCB (B=30, 15 samples seen).  ``dispatch_*``: the host's
    part of it, the tell and next propose dispatched without waiting (what `mjxevo.stream`
    does after a rollout; the rest computes while the host commits and plans)."""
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
            x = bo.propose_jit(state, config)
            jax.block_until_ready(x)
            dispatched = []

            def dispatch():
                # What the stream's host does per chunk after a rollout: the tell and the next
                # propose, dispatched; the device (or JAX's CPU threads) computes them later.
                t0 = time.perf_counter()
                nxt = bo.propose_jit(bo.tell_jit(state, x, f), config)
                dispatched.append(time.perf_counter() - t0)
                return jax.block_until_ready(nxt)

            _best(dispatch, reps + 2)
            out[f"dispatch_{kind}_{size}"] = min(dispatched[1:])
    return out


def _outcomes(bodies, budget: int, rng) -> list:
    from mjxevo.lifetime import BodyOutcome

    dims = [b.learn_dimension(5) for b in bodies]
    return [BodyOutcome(float(rng.random()), rng.random(d), rng.random((budget, d)), rng.random(budget), 0) for d in dims]


def _non_fitting_body(sim, cfg, rng):
    """A random body of the most modules allowed that the current template cannot host."""
    from mjxevo.body.genotype import random_body

    for _ in range(200):
        b = random_body(rng, cfg.body.max_modules, cfg.control.n_controllers, cfg.body.brick_probability, geometry=cfg.body.geometry)
        if not sim.fits(b):
            return b
    return None


def measure_host(full, measured, backend, reps: int, generations: int, log, late_modules: int | None = None) -> dict:
    """The host work of the stream, measured with real runs (the ``measured`` ones) on the
    stream's backend (made for ``full``, the study).

    Generation 0 of every measured run first, as the stream starts it: plans (initial
    populations), one prepare over the context of all of them (the first template growth),
    the other chunks prepared, each chunk's learner started; then ``generations`` more
    generations of every run (the first a warm-up, not counted), each planned, prepared,
    its learner started, recorded, written (transaction, checkpoint).  Then the step's
    batch (`device_batch`) at every bucket, and one forced template growth with the
    rewrite of ``sum(offspring)`` live rows.  Per budget: medians."""
    from mjxevo.lifetime import chunk_learning, chunk_slices

    rng = np.random.default_rng(1)
    tmp = Path(tempfile.mkdtemp(prefix="bench-stream-"))
    states = [R.RunState(c, tmp / f"{c.terrain.name}-b{c.learn.budget}-c{c.control.n_controllers}-s{c.seed}", resume=False,
                         resolved_backend=backend.name) for c in measured]
    budgets = sorted({c.learn.budget for c in measured})
    samples = {b: {k: [] for k in ("plan0", "prepare0", "learn_start0", "plan", "prepare", "learn_start", "record", "transaction", "checkpoint")}
               for b in budgets}
    sim = getattr(backend, "sim", None)
    growths = lambda: int(getattr(sim, "template_growths", 0))  # noqa: E731
    out: dict = {"measured_runs": len(measured), "study_runs": len(full)}

    def start(state, plan, key: str) -> list:
        """Prepare the plan's chunks and start their learners; returns the handles."""
        cfg, b = state.cfg, state.cfg.learn.budget
        handles = []
        for part in chunk_slices(len(plan.bodies), cfg.evolve.offspring):
            bodies = plan.bodies[part]
            g0 = growths()
            t0 = time.perf_counter()
            handles.append(backend.prepare(bodies, context, cfg.terrain))
            t1 = time.perf_counter()
            learning = chunk_learning(bodies, plan.keys[part], cfg.learn, cfg.evolve.offspring)
            next(learning)
            t2 = time.perf_counter()
            if key.startswith("_late") and growths() > g0:
                samples[b].setdefault("late_growths", []).append(t1 - t0)  # a growth: projected as one (`growth`)
                continue
            samples[b].setdefault("prepare" + key, []).append(t1 - t0)
            samples[b].setdefault("learn_start" + key, []).append(t2 - t1)
        return handles

    def commit(state, plan, counted: bool, key: str = "") -> None:
        b = state.cfg.learn.budget
        outs = _outcomes(plan.bodies, b, rng)
        t0 = time.perf_counter()
        rec = R.record_generation(state, plan, outs, backend.name)
        snapshot = R.backend_state(backend, rec.generation)
        t1 = time.perf_counter()
        state.db.commit_generation(rec.generation, rec.rows, rec.population_ids, rec.stats, {"wall_s": 0.0, "evals_per_s": 0.0, "compiles": 0})
        t2 = time.perf_counter()
        R.save_checkpoint(state.checkpoint_dir, rec.generation, snapshot)
        t3 = time.perf_counter()
        if counted:
            for k, v in zip(("record", "transaction", "checkpoint"), (t1 - t0, t2 - t1, t3 - t2)):
                samples[b].setdefault(k + key, []).append(v)

    # Generation 0, as `Stream._start_generations` does it for every run at once.
    plans = []
    for s in states:
        t0 = time.perf_counter()
        plans.append(R.plan_generation(s))
        samples[s.cfg.learn.budget]["plan0"].append(time.perf_counter() - t0)
    context = [b for p in plans for b in p.bodies]
    g0 = growths()
    t0 = time.perf_counter()
    first = backend.prepare(plans[0].bodies[: states[0].cfg.evolve.offspring], context, states[0].cfg.terrain)
    out["initial_growth_s"] = time.perf_counter() - t0
    out["initial_growths"] = growths() - g0
    out["initial_context_bodies"] = len(context)
    out["study_initial_bodies"] = sum(c.evolve.population for c in full)
    del first
    handles0 = [h for s, p in zip(states, plans) for h in start(s, p, "0")]
    log(f"  generation 0 of {len(states)} runs: plans {sum(sum(v['plan0']) for v in samples.values()):.1f} s, first prepare "
        f"(template growth over {len(context)} bodies) {out['initial_growth_s']:.2f} s, {len(handles0)} chunks prepared")
    for s, p in zip(states, plans):
        commit(s, p, counted=False)
    # Later generations: real offspring of every measured run.
    g1 = growths()
    latest: list = []
    for g in range(1, generations + 1):
        counted = g > 1  # generation 1 warms up (first compiles of the learner's shapes, first offspring trees)
        context = [m.body for s in states for m in s.population]
        latest = []
        for s in states:
            t0 = time.perf_counter()
            p = R.plan_generation(s)
            t1 = time.perf_counter()
            key = "" if counted else "_warmup"
            if counted:
                samples[s.cfg.learn.budget]["plan"].append(t1 - t0)
            else:
                samples[s.cfg.learn.budget].setdefault("plan_warmup", []).append(t1 - t0)
                for k in ("prepare", "learn_start"):
                    samples[s.cfg.learn.budget].setdefault(k + key, [])
            latest += start(s, p, key)
            commit(s, p, counted)
    out["observed_growths"] = growths() - g1
    out["observed_generations"] = generations * len(states)
    out["per_budget"] = {str(b): {k: float(np.median(v)) if v else float("nan") for k, v in samples[b].items() if not k.endswith("_warmup")}
                         for b in budgets}
    out["samples"] = {str(b): {k: len(v) for k, v in samples[b].items()} for b in budgets}
    # The step's rows joined into its rollouts, per bucket (template backends).
    buckets = getattr(backend, "buckets", None)
    live = sum(c.evolve.offspring for c in full)  # rows in flight while every run is
    out["device_batch_s"] = {}
    pool = [h for h in handles0 + latest if getattr(h, "host", None) is not None]
    if buckets and sim is not None and pool:
        for size in buckets:
            parts, rows = [], 0
            for h in pool:
                if rows + len(h.host) > size:
                    break
                parts.append(h.host)
                rows += len(h.host)
            out["device_batch_s"][str(size)] = _best(lambda parts=parts, size=size: sim.device_batch(parts, size), reps + 3)[1]
    # A template growth later in the study: one body that does not fit, then the rewrite of
    # the live rows (`_refresh` of every handle in flight, at the next evaluate_many).
    out["growth"] = None
    if sim is not None and hasattr(backend, "_current") and pool:
        big = _non_fitting_body(sim, measured[0], np.random.default_rng(7))
        if big is None:
            log("  no body found that the template cannot host: growth not measured")
        elif growths() >= getattr(sim, "max_templates", 0):
            log("  template budget spent: growth not measured")
        else:
            rewrite = pool[: -(-live // measured[0].evolve.offspring)]  # the handles in flight while every run is (distinct)
            g2 = growths()
            t0 = time.perf_counter()
            backend.prepare([big], [m.body for s in states for m in s.population], measured[0].terrain)
            t1 = time.perf_counter()
            backend._refresh(rewrite)  # as the next submit does
            t2 = time.perf_counter()
            rows = sum(len(h.host) for h in rewrite)
            out["growth"] = {"grew": growths() - g2, "growth_s": t1 - t0, "rewrite_s": t2 - t1, "rewrite_rows": rows,
                             "rewrite_s_per_row": (t2 - t1) / max(rows, 1), "live_rows": live,
                             "max_templates": int(getattr(sim, "max_templates", 0)), "growths_before": g2}
            log(f"  forced template growth: {t1 - t0:.2f} s, rewrite of {rows} live rows {t2 - t1:.2f} s")
    # Late in a run: the EA's bodies grow, and planning, preparing and recording a generation
    # of big bodies cost more (a 30-module body is laid out, checked and written in ~3x the
    # time of an 8-module one).  Every measured run's members get random bodies of
    # ``late_modules`` modules (default the most allowed: an upper bound), then one generation
    # warms up (it grows the template for them) and two more are counted: ``per_budget_late``
    # (a prepare that grew the template is left out: growths are projected as such).
    import dataclasses

    from mjxevo.body.genotype import random_body

    body_rng = np.random.default_rng(11)
    for s in states:
        c = s.cfg
        s.population = [dataclasses.replace(m, body=random_body(body_rng, late_modules or c.body.max_modules, c.control.n_controllers,
                                                                c.body.brick_probability, geometry=c.body.geometry))
                        for m in s.population]
    for counted in (False, True, True):
        key = "_late" if counted else "_late_warmup"
        context = [m.body for s in states for m in s.population]
        for s in states:
            t0 = time.perf_counter()
            p = R.plan_generation(s)
            samples[s.cfg.learn.budget].setdefault("plan" + key, []).append(time.perf_counter() - t0)
            start(s, p, key)
            commit(s, p, counted, "_late")
    out["per_budget_late"] = {str(b): {k.removesuffix("_late"): float(np.median(v)) for k, v in samples[b].items() if k.endswith("_late")}
                              for b in budgets}
    out["late_growths"] = {str(b): len(samples[b].get("late_growths", [])) for b in budgets}
    out["late_modules"] = late_modules or max(c.body.max_modules for c in measured)
    log(f"  generations of {out['late_modules']}-module bodies: " + ", ".join(
        f"B={b} plan {v['plan'] * 1e3:.1f} / prepare {v['prepare'] * 1e3:.1f} / record {v['record'] * 1e3:.1f} ms"
        for b, v in out["per_budget_late"].items()))
    out["template_growths"] = growths()
    for s in states:
        s.db.close()
    shutil.rmtree(tmp, ignore_errors=True)
    return out


# ---- the two schedules, replayed ------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _steps(budget: int) -> int:
    """Sequential steps of a generation: the LHS rows in one (`lifetime.learning_steps`)."""
    from mjxevo.config import LearnConfig
    from mjxevo.lifetime import learning_steps

    return learning_steps(LearnConfig(budget=budget))


@functools.lru_cache(maxsize=None)
def _step_rows(budget: int, step_in_generation: int) -> int:
    """Vectors per body a step of a chunk evaluates: its LHS rows at step 0, else 1."""
    from mjxevo.config import LearnConfig

    return LearnConfig(budget=budget).first_step_rows if step_in_generation == 0 else 1


def _bo_kind(budget: int, step_in_generation: int) -> str | None:
    """Which learner work a step of a chunk costs: random (B=1), the LHS design (no GP; step
    0, with every LHS row: `_bo_cost` counts one per row), UCB."""
    if budget == 1:
        return "random"
    return "design" if step_in_generation == 0 else "ucb"


def _bo_cost(bo_s: dict, budget: int, step_in_generation: int, n: int) -> float:
    """Learner seconds of a chunk of ``n`` at this step (the LHS step: a tell per row)."""
    return _step_rows(budget, step_in_generation) * bo_s[_bo_kind(budget, step_in_generation)](n)


def _bo_seconds(learn: dict) -> dict:
    return {"random": lambda n: learn[f"random_{n}"], "design": lambda n: learn[f"random_{n}"], "ucb": lambda n: learn[f"ucb_{n}"]}


def _kinds(configs):
    key = lambda c: (c.terrain.name, c.learn.budget, c.generations, c.evolve.population, c.evolve.offspring)  # noqa: E731
    kinds = sorted({key(c) for c in configs})
    return kinds, {k: sum(1 for c in configs if key(c) == k) for k in kinds}


def project_groups(configs, group_sim: dict, learn: dict, host: dict) -> dict:
    """Groups in sequence (run_group): one chunk of offspring x runs per BO step, checkpoints
    and transactions in the main thread; ``group_sim[env]``: seconds per 150-body step."""
    bo_s = _bo_seconds(learn)
    kinds, count = _kinds(configs)
    groups = {}
    for k in kinds:
        env, budget, generations, population, offspring = k
        n = count[k]
        width = offspring * n
        gen0_chunks = -(-population * n // width)
        sim_step = group_sim[env]
        h = host[str(budget)]
        per_gen_host = n * (h["plan"] + h["record"] + h["transaction"] + h["checkpoint"])
        steps = _steps(budget)
        # A step: one rollout of the group's chunk per vector of each body (the LHS step: one per row).
        step_s = [_step_rows(budget, s) * sim_step + _bo_cost(bo_s, budget, s, width) for s in range(steps)]
        seconds = 0.0
        for g in range(generations + 1):
            chunks = gen0_chunks if g == 0 else 1
            seconds += chunks * sum(step_s)
            plan = n * (h["plan0"] - h["plan"]) if g == 0 else 0.0
            seconds += per_gen_host + plan + chunks * h["prepare"] * width / offspring  # prepare grows with bodies
        steady = np.mean(step_s) + (per_gen_host + h["prepare"] * width / offspring) / steps
        groups[f"{env}-b{budget}"] = {"steps": (gen0_chunks + generations) * steps, "hours": seconds / 3600, "steady_s_per_step": float(steady), "width": width}
    return {"groups": groups, "groups_hours": sum(g["hours"] for g in groups.values())}


def rollout_model(points: list[tuple[int, float]], buckets, last_only: bool = False) -> "callable":
    """Seconds of a step's rollouts by its rows.  Template backends (``buckets``): rollouts of
    the largest bucket, the last padded up to the smallest bucket that holds it (each
    bucket's best measured figure); MuJoCo C: linear through the measured points.
    ``last_only``: the step's last rollout alone (a backend whose launches cannot overlap,
    MuJoCo Warp: `submit` waits for each rollout before it launches the next, so only the
    last one runs beside the host)."""
    if buckets:
        per_bucket: dict[int, float] = {}
        for rows, t in points:
            b = next(b for b in buckets if b >= rows)
            per_bucket[b] = min(t, per_bucket.get(b, np.inf))

        def f(rows: int) -> float:
            full, rest = divmod(rows, buckets[-1])
            b = next(b for b in buckets if b >= rest)
            last = per_bucket.get(b, per_bucket[buckets[-1]]) if rest else (per_bucket[buckets[-1]] if full else 0.0)
            return last if last_only else full * per_bucket[buckets[-1]] + (last if rest else 0.0)
        return f
    xs, ys = zip(*points)
    slope, icpt = np.polyfit(xs, ys, 1) if len(xs) > 1 else (ys[0] / xs[0], 0.0)
    return lambda rows: max(0.0, icpt + slope * rows) if rows else 0.0


def batch_model(device_batch_s: dict, buckets) -> "callable":
    """Host seconds of joining a step's rows into its rollouts (as `rollout_model` splits them)."""
    if not buckets or not device_batch_s:
        return lambda rows: 0.0
    cost = {int(k): v for k, v in device_batch_s.items()}

    def f(rows: int) -> float:
        full, rest = divmod(rows, buckets[-1])
        return full * cost[buckets[-1]] + (cost[next(b for b in buckets if b >= rest)] if rest else 0.0)
    return f


PIECES = ("learner", "start", "record", "batch", "growth")


def _dispatch_seconds(learn: dict, dispatch: dict) -> dict:
    """Per kind, the host's part of a learner step (its dispatch), at most the whole step."""
    total = _bo_seconds(learn)
    return {k: (lambda n, k=k: min(total[k](n), dispatch.get(f"dispatch_{'random' if k == 'design' else k}_{n}", total[k](n))))
            for k in total}


def project_stream(configs, rollout, batch_host, learn: dict, host: dict, overlap: bool, window=None, dispatch: dict | None = None) -> dict:
    """One stream (`mjxevo.stream`) replayed step by step: run types (runs of one type move
    together; the slack rule treats them alike) with the schedule rule of the module
    docstring (`Stream._slack`; when only deferred runs are left they start at once, as
    `Stream.step` does).  Per step: its rollout, the host work on the critical path (by
    piece), the host work beside the rollout (hidden up to ``window(rows)``, default the
    whole rollout) and the writer's.  A step's learner steps are dispatched after its
    rollout and compute while the host records and starts generations (`Stream.step`):
    with ``dispatch`` (the host's part of each, `measure_learn`) only that part and what
    the rest outlasts the host work by are on the critical path ("learner hidden": the
    rest; paired with the same step's record and start, as they are in steady state)."""
    window = rollout if window is None else window
    bo_s = _bo_seconds(learn)
    host_part = _dispatch_seconds(learn, dispatch) if dispatch is not None else bo_s
    kinds, count = _kinds(configs)
    per = host["per_budget"]
    live_rows = sum(c.evolve.offspring for c in configs)
    # Template growths: the first at step 0 (measured over the measured runs' initial bodies,
    # scaled to the study's), then at most the rest of the template budget, each a growth and
    # the rewrite of the live rows, spread over the study's steps (when they come is unknown).
    first_growth = host["initial_growth_s"] * host["study_initial_bodies"] / max(host["initial_context_bodies"], 1)
    g = host.get("growth")
    later = 0.0
    if g:
        later_growths = max(0, g["max_templates"] - max(1, host.get("initial_growths", 1)))
        later = later_growths * (g["growth_s"] + g["rewrite_s_per_row"] * live_rows)
    chunks_of = lambda k, gen: (-(-k[3] // k[4]) if gen == 0 else 1) * count[k]  # noqa: E731

    def start_cost(k, gen) -> float:
        h = per[str(k[1])]
        if gen == 0:
            return count[k] * h["plan0"] + chunks_of(k, 0) * (h["prepare0"] + h["learn_start0"])
        return count[k] * h["plan"] + chunks_of(k, gen) * (h["prepare"] + h["learn_start"])

    state = {k: {"gen": 0, "step": 0, "join": 0} for k in kinds}
    crit_start, over_start = set(kinds), set()  # types whose start is paid before this step's launch / during its rollout
    deferrals = dict.fromkeys(kinds, 0)
    records = []  # per step: rows, rollout, critical pieces, overlapped, writer
    while state:
        t = len(records)
        if not any(st["join"] <= t for st in state.values()):  # only deferred runs are left: they start now
            for k in over_start:
                state[k]["join"] = t
                deferrals[k] -= 1
            crit_start, over_start = crit_start | over_start, set()
        pieces = dict.fromkeys(PIECES, 0.0)
        pieces["start"] = sum(start_cost(k, state[k]["gen"]) for k in crit_start)
        overlapped = sum(start_cost(k, state[k]["gen"]) for k in over_start)
        pieces["growth"] = first_growth if t == 0 else 0.0
        active = [k for k, st in state.items() if st["join"] <= t]
        rows = 0
        learner_host = 0.0
        for k in active:
            st = state[k]
            chunks = chunks_of(k, st["gen"])
            rows += chunks * k[4] * _step_rows(k[1], st["step"])
            pieces["learner"] += chunks * _bo_cost(bo_s, k[1], st["step"], k[4])
            learner_host += chunks * _bo_cost(host_part, k[1], st["step"], k[4])
        writer = 0.0
        committed = []
        for k in active:
            st, budget, generations = state[k], k[1], k[2]
            st["step"] += 1
            if st["step"] == _steps(budget):  # committed: recorded in the main thread, written by the writer
                h = per[str(budget)]
                pieces["record"] += count[k] * h["record"]
                writer += count[k] * (h["transaction"] + h["checkpoint"])
                st["gen"], st["step"] = st["gen"] + 1, 0
                if st["gen"] > generations:
                    del state[k]
                else:
                    committed.append(k)
        longest = max(((k[2] + 1 - st["gen"]) * _steps(k[1]) - st["step"] for k, st in state.items()), default=0)
        crit_start, over_start = set(), set()
        for k in committed:
            st = state[k]
            if overlap and (k[2] + 1 - st["gen"]) * (_steps(k[1]) + 1) <= longest:  # slack: planned during the next rollout
                st["join"] = t + 2
                over_start.add(k)
                deferrals[k] += 1
            else:
                st["join"] = t + 1
                crit_start.add(k)
        pieces["batch"] = batch_host(rows)
        hidden = min(pieces["learner"] - learner_host, pieces["record"] + pieces["start"])
        pieces["learner"] -= hidden
        records.append((rows, rollout(rows), pieces, overlapped, writer, window(rows), hidden))
    steps = len(records)
    later_per_step = later / max(steps, 1)
    phases: dict[int, dict] = {}
    seconds = writer_total = 0.0
    for rows, roll, pieces, overlapped, writer, beside, hidden in records:
        pieces = dict(pieces, growth=pieces["growth"] + later_per_step)
        excess = max(0.0, overlapped - beside)
        critical = sum(pieces.values()) + excess
        step_s = max(roll + critical, writer)
        seconds += step_s
        writer_total += writer
        p = phases.setdefault(rows, {"steps": 0, "rollout_s": 0.0, "host_critical_s": 0.0, "host_overlapped_s": 0.0, "overlap_excess_s": 0.0,
                                     "writer_s": 0.0, "step_s": 0.0, "learner_hidden_s": 0.0, **{f"critical_{k}_s": 0.0 for k in PIECES}})
        p["steps"] += 1
        for name, v in (("rollout_s", roll), ("host_critical_s", critical), ("host_overlapped_s", overlapped), ("overlap_excess_s", excess),
                        ("writer_s", writer), ("step_s", step_s), ("learner_hidden_s", hidden), *((f"critical_{k}_s", pieces[k]) for k in PIECES)):
            p[name] += v
    table = []
    for rows, p in phases.items():
        n = p["steps"]
        entry = {"bodies": rows, "steps": n, "hours": p["step_s"] / 3600, **{k: v / n for k, v in p.items() if k not in ("steps",)}}
        entry["ratio"] = entry["host_critical_s"] / entry["rollout_s"] if entry["rollout_s"] > 0 else float("inf")
        table.append(entry)
    table.sort(key=lambda e: -e["steps"])
    rollout_total = sum(r[1] for r in records)
    hidden_total = sum(r[6] for r in records)
    critical_total = sum(e["host_critical_s"] * e["steps"] for e in table)
    return {"overlap": overlap, "stream_hours": seconds / 3600, "stream_steps": steps, "rollout_hours": rollout_total / 3600,
            "host_critical_hours": critical_total / 3600, "stream_writer_hours": writer_total / 3600,
            "learner_hidden_hours": hidden_total / 3600, "learner_dispatch_from": None if dispatch is None else "measured",
            "device_busy": rollout_total / seconds if seconds else 0.0, "first_growth_s": first_growth,
            "later_growths_s": later, "deferred_generations": {f"{k[0]}-b{k[1]}": v * count[k] for k, v in deferrals.items()},
            "phases": table}


# ---- driver ---------------------------------------------------------------------------------------


def project_studies(studies: list[Path], planned: dict, rollouts: dict, buckets, concurrent: bool, host: dict, learn: dict,
                    dispatch: dict, overlap: list[str], duration: float, backend: str) -> dict:
    """Both schedules of every study replayed with one set of figures (``planned``: configs
    already planned, by study file)."""
    # The device part of each rollout: the GPU figures' (or this machine's) step less its
    # measured batch-joining host part, which the projection counts as host work instead.
    points = sorted((v["batch"], v["s30"] - v.get("host_s", 0.0)) for v in rollouts["stream"].values())
    rollout = rollout_model(points, buckets)
    window = rollout if concurrent else rollout_model(points, buckets, last_only=True)
    batch_host = batch_model(host["device_batch_s"], buckets)
    group_sim = {env: v["s30"] for env, v in rollouts["groups"].items()}
    projections = {}
    for study in studies:
        configs = planned.get(study) or plan(study, None, duration, backend)
        entry = {"runs": len(configs), "bodies_per_step": sum(c.evolve.offspring for c in configs)}
        try:
            entry.update(project_groups(configs, group_sim, learn, host["per_budget"]))
        except KeyError as e:  # a lockstep group wider than the learner chunks measured (paper10: 300)
            entry.update(groups={}, groups_hours=float("nan"), groups_missing=f"no learner figure {e} for its lockstep groups")
        for mode in overlap:
            entry[f"overlap {mode}"] = project_stream(configs, rollout, batch_host, learn, host, mode == "on", window, dispatch)
        if host.get("per_budget_late"):  # every generation as costly as one of late bodies (default max-size: an upper bound)
            late = dict(host, per_budget={b: {**v, **host["per_budget_late"].get(b, {})} for b, v in host["per_budget"].items()})
            entry["overlap on, late bodies"] = project_stream(configs, rollout, batch_host, learn, late, True, window, dispatch)
        projections[study.stem] = entry
    return projections


def replay(path: Path, studies: list[Path], overlap: list[str]) -> list[dict]:
    """The studies projected again with the figures a bench_stream JSON stored (its rollouts,
    learner steps and host work; nothing measured here): e.g. paper10.toml with figures
    measured on paper.toml's runs.  Its rollouts beyond the measured batches come from the
    model (`rollout_model`: the largest bucket's rollouts, the rest padded up; MuJoCo C: linear),
    not from a measurement at that width."""
    data = json.loads(Path(path).read_text())
    out = []
    for r in data["results"]:
        rollouts = r["gpu_figures"]["sim"] if r.get("gpu_figures") else r["sim"]
        buckets = tuple(sorted({v["bucket"] for v in rollouts["stream"].values() if v.get("bucket")})) or None
        learn = r["learn_s_per_step"]
        here = r.get("learn_s_per_step_here", {})
        dispatch = {k: v for k, v in (learn if any(k.startswith("dispatch_") for k in learn) else here).items() if k.startswith("dispatch_")}
        concurrent = r.get("beside_window") != "the last rollout of a step (launches do not overlap)"
        projections = project_studies(studies, {}, rollouts, buckets, concurrent, r["host"], learn, dispatch, overlap, r["duration"], r["backend"])
        out.append({"backend": r["backend"], "device": r["device"], "from": str(path), "measured": data.get("date"),
                    "sources": r.get("sources"), "projections": projections})
    return out


def print_replay(res: dict) -> None:
    print(f"\n## {res['backend']} ({res['device']}), figures from {res['from']} ({res['measured']}), replayed")
    print("\n| study | runs | bodies per step | stream steps | stream h (overlap off) | stream h (overlap on) | device busy (on) "
          "| steady step s (on) | groups in sequence h |\n|---|---|---|---|---|---|---|---|---|")
    for study, p in res["projections"].items():
        on, off = p.get("overlap on"), p.get("overlap off")
        q = on or off
        steady = next((e for e in q["phases"] if e["bodies"] == p["bodies_per_step"]), None)
        print(f"| {study} | {p['runs']} | {p['bodies_per_step']:,} | {q['stream_steps']:,} | {off['stream_hours']:.1f} | "
              f"{on['stream_hours']:.1f} | {on['device_busy'] * 100:.0f} % | {steady['step_s']:.2f} | {p['groups_hours']:.1f} |"
              if on and off else f"| {study} | {p['runs']} | {p['bodies_per_step']:,} | {q['stream_steps']:,} | {q['stream_hours']:.1f} | | | | |")


def load_gpu_figures(path: Path, backend: str) -> dict:
    """The rollouts (``sim``) and learner steps of one backend's result in a bench_stream JSON."""
    data = json.loads(Path(path).read_text())
    found = [r for r in data["results"] if r["backend"] == backend]
    if not found:
        raise SystemExit(f"--gpu-figures {path}: no result of backend {backend!r} (has {', '.join(r['backend'] for r in data['results'])})")
    r = found[0]
    return {"file": str(path), "backend": backend, "device": r["device"], "date": data.get("date"), "machine": data.get("machine"),
            "argv": data.get("argv"), "runs": r["runs"], "sim": {"groups": r["sim"]["groups"], "stream": r["sim"]["stream"]},
            "learn_s_per_step": r["learn_s_per_step"]}


def bench_backend(name: str, a, log) -> dict:
    import jax

    t_start = time.perf_counter()
    studies = a.study
    full = plan(studies[0], None, a.duration, name, a.workers)
    measured = plan(studies[0], a.seeds, a.duration, name, a.workers) if a.seeds is not None else full
    # Host work: on the given seeds' runs, else on one run of each (terrain, budget, controllers).
    first_seed = {}
    for c in full:
        first_seed.setdefault((c.terrain.name, c.learn.budget, c.control.n_controllers), c)
    host_runs = measured if a.seeds is not None else list(first_seed.values())
    log(f"[{name}] {len(measured)} of the {len(full)} runs of {studies[0].name} measured ({len(host_runs)} for the host work), "
        f"{a.duration} s per evaluation (scaled to {STUDY_DURATION:.0f} s); load average {os.getloadavg()[0]:.1f}")
    gpu = load_gpu_figures(a.gpu_figures, a.gpu_backend or name) if a.gpu_figures else None
    sim = None
    if gpu is None:
        sim = measure_sim(full, measured, a.workers, a.reps, log)
        backend = sim.pop("_backend")
        short = None
        if name == "mujoco":  # no compiles: a second, very short measurement separates the fixed cost per step
            log(f"[{name}] again at {SHORT_DURATION} s")
            full_short = plan(studies[0], None, SHORT_DURATION, name)
            short = measure_sim(full_short, plan(studies[0], a.seeds, SHORT_DURATION, name) if a.seeds is not None else full_short,
                                a.workers, a.reps, log)
            short.pop("_backend").close()
        for part in ("groups", "stream"):
            for k, v in sim[part].items():
                v["s30"] = scaled(v, a.duration, None if short is None else dict(short[part][k], duration=SHORT_DURATION))
        rollouts = sim
    else:
        log(f"[{name}] rollouts and learner steps from {gpu['file']} ({gpu['backend']} on {gpu['device']}, {gpu['date']}); not measured here")
        backend = make_stream_backends(full, workers=a.workers, quiet=True)[0]
        rollouts = gpu["sim"]
        template_sim = getattr(backend, "sim", None)
        if template_sim is not None and hasattr(template_sim, "derive_on_device") and not a.derive_here:
            # As the GPU host works: it writes the bodies' values and leaves what mj_setConst
            # derives to the device (the CPU's default is to derive here, which is faster on a
            # CPU).  The derivation itself then runs here inside the batch join, so it is counted
            # as host work although a GPU does it.
            template_sim.derive_on_device = True
    log(f"[{name}] learner steps")
    width = max(c.evolve.offspring for c in full) * max(
        sum(1 for x in full if (x.terrain.name, x.learn.budget) == (c.terrain.name, c.learn.budget)) for c in full)
    offspring = max(c.evolve.offspring for c in full)
    learn_here = measure_learn([offspring] if gpu else sorted({offspring, width}), a.reps)
    learn = gpu["learn_s_per_step"] if gpu else learn_here
    # The host's part of a learner step: the GPU figures' own, if they measured it, else this
    # host's (dispatching is host work; the rest of the GPU's step is taken as device time).
    dispatch = {k: v for k, v in (gpu["learn_s_per_step"] if gpu and any(k.startswith("dispatch_") for k in gpu["learn_s_per_step"])
                                  else learn_here).items() if k.startswith("dispatch_")}
    log(f"[{name}] host work of the stream")
    load0 = os.getloadavg()[0]
    host = measure_host(full, host_runs, backend, a.reps, max(2, a.host_generations), log, a.late_modules)
    host["load_average"] = [load0, os.getloadavg()[0]]  # 1-min load at its start and end (a shared machine)
    host_device = str(getattr(getattr(backend, "sim", None), "device", "") or "")
    buckets = getattr(backend, "buckets", None)
    if gpu:
        gpu_buckets = sorted({v["bucket"] for v in rollouts["stream"].values() if v.get("bucket")})
        if buckets and gpu_buckets and tuple(gpu_buckets) != tuple(buckets):
            log(f"  warning: the GPU figures' buckets {gpu_buckets} differ from this backend's {list(buckets)}; projecting with the GPU's")
        buckets = tuple(gpu_buckets) or None
    concurrent = bool(getattr(getattr(backend, "sim", None), "concurrent_launches", True))
    projections = project_studies(studies, {studies[0]: full}, rollouts, buckets, concurrent, host, learn, dispatch, a.overlap,
                                  a.duration, name)
    backend.close()
    sources = {
        "rollout s per step (30-s evaluations)": (f"{gpu['file']}: {gpu['backend']} on {gpu['device']}, {gpu['date']} (its sim.stream s30 less host_s)"
                                                  if gpu else f"measured here: {name}, {a.duration}-s rollouts scaled to 30 s"),
        "learner propose + tell per chunk per step": (f"{gpu['file']} (learn_s_per_step, JAX on {gpu['device']})" if gpu
                                                      else f"measured here (JAX on {jax.devices()[0].device_kind})"),
        "plan, prepare, learner start, record, batch join, template growth, writer": (
            f"measured here: {platform.node()}, {os.cpu_count()} cores (1-min load {host['load_average'][0]:.1f} -> {host['load_average'][1]:.1f}), "
            f"backend {name}" + (f" on Warp's {host_device} device" if name == "warp" and host_device else "")
            + (", mj_setConst's fields derived on the device as on a GPU host" if getattr(getattr(backend, "sim", None), "derive_on_device", False) else "")),
    }
    return {"backend": name, "device": str(jax.devices()[0].device_kind) if name != "mujoco" else f"{os.cpu_count()} CPU cores",
            "jax_device": str(jax.devices()[0].device_kind), "workers": a.workers, "runs": len(full), "measured_runs": len(measured),
            "duration": a.duration, "sources": sources, "gpu_figures": gpu, "sim": sim, "learn_s_per_step": learn,
            "learn_s_per_step_here": learn_here, "host": host, "projections": projections,
            "beside_window": "the whole rollout of a step" if concurrent else "the last rollout of a step (launches do not overlap)",
            "bench_s": time.perf_counter() - t_start}


def print_tables(res: dict) -> None:
    gpu = res["gpu_figures"]
    print(f"\n## {res['backend']} (host on {res['device']}; JAX on {res['jax_device']}), {res['measured_runs']} of {res['runs']} runs measured, "
          f"projected to {STUDY_DURATION:.0f}-s evaluations")
    print("\n| figures | from |\n|---|---|")
    for k, v in res["sources"].items():
        print(f"| {k} | {v} |")
    sim = res["sim"] if res["sim"] is not None else gpu["sim"]
    where = "measured here" if res["sim"] is not None else f"{gpu['device']}, from {Path(gpu['file']).name}"
    print(f"\n| schedule ({where}) | bodies per step | s per step (measured) | host part s | s per step at 30 s | first call s |")
    print("|---|---|---|---|---|---|")
    for env, v in sim["groups"].items():
        print(f"| group {env} (lockstep) | {v['batch']} | {v['s']:.3f} | {v['host_s']:.3f} | {v['s30']:.2f} | {v['first_s']:.1f} |")
    for name, v in sim["stream"].items():
        bucket = f" (bucket {v['bucket']})" if v.get("bucket") else ""
        print(f"| stream, {name} | {v['batch']}{bucket} | {v['s']:.3f} | {v['host_s']:.3f} | {v['s30']:.2f} | {v['first_s']:.1f} |")
    if res["sim"] is not None:
        ident = res["sim"]["identity"]
        print(f"\nidentity: max |dfitness| stream vs each handle alone {ident['max_abs_fitness_diff_stream_vs_handle_alone']:.3g} "
              f"({ident['handles_checked']} handles); stream vs groups {ident['max_abs_fitness_diff_stream_vs_groups']:.3g} "
              f"({ident['group_bodies_checked']} bodies); compiles during the stream's steps {res['sim']['stream_compiles']}, "
              f"fallback bodies {res['sim']['fallback_bodies']}")
    learn, here = res["learn_s_per_step"], res["learn_s_per_step_here"]
    sizes = sorted({int(k.split("_")[1]) for k in learn if not k.startswith("dispatch_")})
    src = f"{gpu['device']}" if gpu else "here"
    print(f"\n| learner step (propose + tell) | " + " | ".join(f"chunk {n} ({src})" for n in sizes)
          + (" | chunk 10 (here, not used) |" if gpu else " |") + "\n|---|" + "---|" * (len(sizes) + bool(gpu)))
    for kind in ("random", "ucb"):
        extra = f" | {here.get(f'{kind}_10', float('nan')) * 1e3:.1f} ms" if gpu else ""
        print(f"| {kind} | " + " | ".join(f"{learn[f'{kind}_{n}'] * 1e3:.1f} ms" for n in sizes) + extra + " |")
    shares = {k: v for k, v in {**here, **learn}.items() if k.startswith("dispatch_")}
    if shares:
        print("\nhost's part of a learner step (tell + next propose dispatched, not waited for): "
              + ", ".join(f"{k.removeprefix('dispatch_')} {v * 1e3:.2f} ms" for k, v in sorted(shares.items())))
    h = res["host"]
    print(f"\nhost work measured here ({h['measured_runs']} runs; medians), ms:\n")
    print("| budget | gen 0: plan (50 bodies) | gen 0: prepare 10 | gen 0: learner start | plan (EA) | prepare 10 bodies | learner start "
          "| record | transaction (writer) | checkpoint (writer) |\n|---|---|---|---|---|---|---|---|---|---|")
    for b, v in h["per_budget"].items():
        print(f"| {b} | " + " | ".join(f"{v[k] * 1e3:.1f}" for k in ("plan0", "prepare0", "learn_start0", "plan", "prepare", "learn_start", "record",
                                                                       "transaction", "checkpoint")) + " |")
    batch = ", ".join(f"{k} rows {v * 1e3:.1f} ms" for k, v in h["device_batch_s"].items()) or "none (no template)"
    print(f"\nfirst template growth over {h['initial_context_bodies']} initial bodies {h['initial_growth_s']:.2f} s "
          f"(study: {h['study_initial_bodies']} bodies); growths seen in {h['observed_generations']} later generations: {h['observed_growths']}; "
          f"step's batch join: {batch}")
    if h.get("growth"):
        g = h["growth"]
        print(f"forced growth: {g['growth_s']:.2f} s, then rewriting {g['rewrite_rows']} live rows {g['rewrite_s']:.2f} s "
              f"({g['rewrite_s_per_row'] * 1e3:.2f} ms per row); template budget {g['max_templates']} growths")
    for study, p in res["projections"].items():
        print(f"\n### {study}: {p['runs']} runs, 30-s evaluations")
        for mode in ("overlap off", "overlap on"):
            if mode not in p:
                continue
            q = p[mode]
            print(f"\n{mode}: one stream {q['stream_steps']:,} steps, **{q['stream_hours']:.1f} h** (rollouts {q['rollout_hours']:.1f} h, "
                  f"host on the critical path {q['host_critical_hours']:.1f} h, device busy {q['device_busy'] * 100:.0f} %; "
                  f"writer {q['stream_writer_hours']:.1f} h in the background)")
            print("\n| bodies per step | steps | rollout s | host on critical path s | host / rollout | of which learner / start / record / "
                  "batch / growth s | learner beside the host s (hidden) | overlapped host s (hidden) | step s | hours |\n|---|---|---|---|---|---|---|---|---|---|")
            shown = q["phases"][:6] + [e for e in q["phases"][6:] if e["bodies"] == 3300]
            for e in shown:
                parts = " / ".join(f"{e[f'critical_{k}_s']:.3f}" for k in PIECES)
                print(f"| {e['bodies']} | {e['steps']:,} | {e['rollout_s']:.2f} | {e['host_critical_s']:.3f} | {e['ratio'] * 100:.1f} % | {parts} | "
                      f"{e.get('learner_hidden_s', 0.0):.3f} | {e['host_overlapped_s']:.3f} | {e['step_s']:.2f} | {e['hours']:.1f} |")
            if len(q["phases"]) > len(shown):
                rest = [e for e in q["phases"] if e not in shown]
                print(f"| {len(rest)} other sizes | {sum(e['steps'] for e in rest):,} | | | | | | | | {sum(e['hours'] for e in rest):.1f} |")
            if any(q["deferred_generations"].values()):
                print(f"\ngenerations planned beside a rollout (slack): {q['deferred_generations']}")
        print(f"\ngroups in sequence: {sum(v['steps'] for v in p['groups'].values()):,} steps, {p['groups_hours']:.1f} h", flush=True)
        for mode in ("overlap off", "overlap on", "overlap on, late bodies"):
            if mode in p:
                q = p[mode]
                ratio = {e["bodies"]: e["ratio"] for e in q["phases"]}
                label = f"overlap on, every generation of {res['host'].get('late_modules')}-module bodies" if mode.endswith("late bodies") else mode
                print(f"{study}, {label}: {q['stream_hours']:.1f} h; host / rollout at 900 bodies "
                      f"{ratio.get(900, float('nan')) * 100:.1f} %, at 3300 {ratio.get(3300, float('nan')) * 100:.1f} %")
    print(f"\nbench took {res['bench_s']:.0f} s", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backends", default="mujoco", help="comma list of backends: mujoco, mjx, warp (any backend mjxevo.sim.make_backend knows)")
    p.add_argument("--study", type=Path, nargs="+", default=[ROOT / "experiments" / "paper.toml", ROOT / "experiments" / "paper-claims.toml",
                                                           ROOT / "experiments" / "paper10.toml"],
                   help="study files to project (default paper.toml, paper-claims.toml and paper10.toml); measured with the first one's "
                   "runs (paper10's 1,800-body steps then come from the rollout model; put it first to measure them)")
    p.add_argument("--replay", type=Path, help="measure nothing: project the studies again with the figures of this bench_stream JSON")
    p.add_argument("--seeds", help="measure on these seeds' runs only (e.g. 0: a fifth of paper.toml's); the projection replays every run")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per measured rollout (default 1)")
    p.add_argument("--reps", type=int, default=2, help="timed repetitions after the warm-up call (default 2)")
    p.add_argument("--host-generations", type=int, default=3, help="generations of every measured run for the host figures, the first a warm-up (default 3)")
    p.add_argument("--workers", type=int, help="MuJoCo C worker processes (default all cores)")
    p.add_argument("--gpu-figures", type=Path, help="a bench_stream JSON measured on a GPU: project with its rollouts and learner steps "
                   "(not measured here), with the host work measured here")
    p.add_argument("--derive-here", action="store_true", help="with --gpu-figures: derive what mj_setConst would on this host "
                   "(the CPU's way) instead of on the device (the GPU host's way, the default)")
    p.add_argument("--late-modules", type=int, help="module count of the bodies of the late-run host measurement "
                   "(default: the most allowed, an upper bound)")
    p.add_argument("--gpu-backend", help="which backend's result of --gpu-figures to use (default: the backend measured)")
    p.add_argument("--overlap", default="off,on", help="the stream's schedule rule: on (slack runs plan beside the rollout), off, or both (default off,on)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "stream.json")
    a = p.parse_args()
    a.overlap = [m.strip() for m in a.overlap.split(",")]
    if not a.overlap or any(m not in ("on", "off") for m in a.overlap):
        p.error(f"--overlap {','.join(a.overlap)}: allowed on, off or off,on")
    if a.replay is not None:
        results = replay(a.replay, a.study, a.overlap)
        for res in results:
            print_replay(res)
        write_json(a.out, {"machine": platform.node(), "argv": sys.argv[1:], "date": time.strftime("%Y-%m-%d %H:%M"), "replayed": str(a.replay),
                           "results": results}, default=str)
        return 0
    results = []
    for name in a.backends.split(","):
        res = bench_backend(name.strip(), a, lambda msg: print(msg, file=sys.stderr, flush=True))
        print_tables(res)
        results.append(res)
        write_json(a.out, {"machine": platform.node(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
                           "argv": sys.argv[1:], "date": time.strftime("%Y-%m-%d %H:%M"), "results": results}, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
