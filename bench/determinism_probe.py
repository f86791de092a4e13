"""Run-to-run determinism of MuJoCo Warp on the study's own programs (issue 37 item 3).

Two checks, for bench_gpu_step (``--determinism-check``):

``replay_equal(jobs, repeats)``: the step's programs launched again ``repeats`` times from the
same rows and controllers; whether every world's fitness came out equal bit for bit, and the
largest difference.  That is what decides whether two runs of a study stay equal.

``stage_probe(program, pairs)``: where a difference is born.  From one state (the program's data
after its rollout: walking bodies, contacts), ``pairs`` times: two copies of that state each run
the stages of one physics step in MuJoCo Warp's order (kinematics, collision, constraint rows,
composite inertia, factorisation, transmission, velocity, actuation, acceleration, the solver,
Euler's update), and after each stage every Data array of the two copies is compared.  The first
stage whose output differs holds a reduction whose result depends on the order of its float
atomics (or of its rows) under the program's `opt.deterministic`.

On Warp's CPU device kernels run in one order, so both checks find equality there (the
functions are exercised, not the card's behaviour).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def clone(value):
    """A deep copy of a MuJoCo Warp Data (its arrays copied on their device)."""
    import warp as wp  # Warp: only the GPU bench needs it, loaded late on purpose

    if isinstance(value, wp.array):
        return wp.clone(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: clone(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init})
    if isinstance(value, (list, tuple)):
        return type(value)(clone(v) for v in value)
    return value


def arrays(value, prefix: str = "") -> dict[str, np.ndarray]:
    """Every array of a Data (nested structs flattened into dotted names), on the host."""
    import warp as wp  # Warp: only the GPU bench needs it, loaded late on purpose

    out = {}
    if isinstance(value, wp.array):
        out[prefix] = value.numpy()
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            out.update(arrays(getattr(value, f.name), f"{prefix}.{f.name}" if prefix else f.name))
    return out


def differing(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Arrays that differ between two snapshots, with their largest absolute difference."""
    out = {}
    for name, x in a.items():
        y = b[name]
        if x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
            if x.shape == y.shape and np.issubdtype(x.dtype, np.number):
                diff = np.abs(x.astype(np.float64) - y.astype(np.float64))
                out[name] = float(np.nanmax(diff)) if diff.size else 0.0
            else:
                out[name] = float("nan")
    return out


def stages(mjw):
    """One physics step as MuJoCo Warp's forward + Euler run it (no sleep, no islands), in order."""
    from mujoco.mjx.third_party.mujoco_warp._src import forward, smooth  # MuJoCo Warp internals: this probe alone

    return [
        ("kinematics", lambda m, d: forward.fwd_kinematics(m, d)),
        ("collision", lambda m, d: mjw.collision(m, d)),
        ("make_constraint", lambda m, d: mjw.make_constraint(m, d)),
        ("crb", lambda m, d: smooth.crb(m, d)),
        ("factor_m", lambda m, d: smooth.factor_m(m, d)),
        ("transmission", lambda m, d: smooth.transmission(m, d)),
        ("fwd_velocity", lambda m, d: mjw.fwd_velocity(m, d)),
        ("fwd_actuation", lambda m, d: mjw.fwd_actuation(m, d)),
        ("fwd_acceleration", lambda m, d: mjw.fwd_acceleration(m, d)),
        ("solve", lambda m, d: mjw.solve(m, d)),
        ("euler", lambda m, d: mjw.euler(m, d)),
    ]


def stage_probe(program, pairs: int = 4) -> dict:
    """Where two runs of one physics step from the same state first differ (see the module docstring)."""
    import warp as wp  # Warp: only the GPU bench needs it, loaded late on purpose

    from mujoco.mjx.third_party import mujoco_warp as mjw  # MuJoCo Warp: this probe alone

    m = program.model
    start = clone(program.data)
    wp.synchronize()
    found: dict[str, dict[str, float]] = {}
    order = [name for name, _ in stages(mjw)]
    with program.scope():
        for _ in range(pairs):
            a, b = clone(start), clone(start)
            for name, run in stages(mjw):
                run(m, a)
                run(m, b)
                wp.synchronize()
                diff = differing(arrays(a), arrays(b))
                if diff:
                    seen = found.setdefault(name, {})
                    for k, v in diff.items():
                        seen[k] = max(seen.get(k, 0.0), v) if np.isfinite(v) else v
                    break  # later stages inherit the difference
    first = min(found, key=order.index) if found else None
    return dict(pairs=pairs, deterministic_flags=int(m.opt.deterministic), first_differing_stage=first,
                differing=found, stages=order)


def replay_equal(jobs, repeats: int = 2) -> dict:
    """The (simulator, batch, learned) jobs of one step launched ``repeats`` more times: whether every
    world's fitness repeats bit for bit."""
    from mjxevo.sim.backends.warp_backend import launch_together  # Warp: only the GPU bench needs it, loaded late on purpose

    results = []
    for _ in range(repeats):
        launched = launch_together(jobs)
        results.append([sim.collect(job)[0] for (sim, _, _), job in zip(jobs, launched)])
    first = np.concatenate(results[0])
    worst = max(float(np.abs(np.concatenate(r) - first).max()) for r in results[1:]) if repeats > 1 else 0.0
    unequal = sum(int(np.count_nonzero(np.concatenate(r) != first)) for r in results[1:])
    return dict(repeats=repeats, worlds=int(first.size), equal=unequal == 0, unequal_worlds=unequal, max_abs_diff=worst)
