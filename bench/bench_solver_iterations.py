"""How many Newton iterations a batch of a study's bodies needs per physics step (issue 29
item 3: "one slow body holds the whole batch in the solver"), on MuJoCo C.

MuJoCo Warp's solver loop runs until the last world of a batch has converged, so a step of
a batch costs the iterations of its slowest world.  For the first --bodies initial bodies of
a study (default paper.toml: 750 flat, 150 hills), each with its own random controller, this
records MuJoCo C's `solver_niter` at every physics step of --duration s under the default
physics and under looser --tolerances, and reports per tolerance:

  mean      iterations of a body-step (what a batch would cost if each world stopped alone);
  batch     iterations of the slowest body at each step, averaged over the steps (what one
            batch of all the bodies costs);
  groups    the same for the bodies cut into --groups batches by size, each waiting for its
            own slowest (the slowest group per step, averaged).

With --lanes K,..: the bodies dealt round-robin into K batches that each run on their own
(CUDA streams: each batch's loop ends with its own slowest world), per batch the mean over
the steps of its slowest body (the slowest and the mean batch); and, at the preset's
tolerance, the same for the median body (by modules) with every body's controller, i.e. a
batch of one body's distinct gaits (a BO step of one body; the raw-body baseline with
distinct controllers), against the mixed bodies.

    python bench/bench_solver_iterations.py --bodies 900 --duration 3 --out bench/solver-iterations-cpu.json

Prints a table and writes JSON.  A tolerance other than the preset's changes the physics: it
may ship only with a fidelity table on evolved gaits (tests/test_physics_default.py).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from datetime import date
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402


def physics_steps(cfg, body, learned, duration: float, tolerance: float | None = None):
    """One body's rollout on MuJoCo C (its controller from ``learned``), yielding its MjData
    after every physics step; ``tolerance`` overrides the solver's."""
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.control import control_step, decode_genes, hinge_genes
    from mjxevo.run.backends import sim_settings

    s = sim_settings(cfg)
    m = mujoco.MjModel.from_xml_string(body_to_mjcf(body, s.body, s.terrain, s.physics, s.fitness.spawn_clearance))
    if tolerance is not None:
        m.opt.tolerance = tolerance
    d = mujoco.MjData(m)
    control = dataclasses.replace(s.control, duration=duration)
    genes = hinge_genes(body, learned, control.genes_per_set)
    params = decode_genes(np.asarray(genes, float))
    n = len(genes)
    neighbours = body.neighbour_matrix(control.neighbour_distance).astype(bool).reshape(n, n)
    phase = np.zeros(n)
    substeps = int(round(control.control_dt / m.opt.timestep))
    for _ in range(control.control_steps):
        target, phase = control_step(phase, d.sensordata[:n], params, neighbours, control, s.body.geometry.joint_range, np)
        d.ctrl[0::2] = target
        for _ in range(substeps):
            mujoco.mj_step(m, d)
            yield d


def iterations(cfg, body, learned, duration: float, tolerance: float) -> np.ndarray:
    """solver_niter at every physics step of one body's rollout (MuJoCo C)."""
    return np.array([d.solver_niter[0] for d in physics_steps(cfg, body, learned, duration, tolerance)], np.int32)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--bodies", type=int, default=900)
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--tolerances", default="1e-8,1e-6,1e-5")
    p.add_argument("--groups", type=int, default=4)
    p.add_argument("--lanes", default="", help="K,.. batches run on their own (round-robin), and the one-body comparison")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "solver-iterations-cpu.json")
    a = p.parse_args()
    import bench_classes

    pairs = bench_classes.study_bodies(a.study, a.bodies)
    learned = np.random.default_rng(0).random((len(pairs), 40))
    sizes = np.array([b.n_modules for _, b in pairs])
    order = np.argsort(sizes, kind="stable")
    groups = np.array_split(order, a.groups)
    res = dict(bench="solver_iterations", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:], bodies=len(pairs), rows=[])
    table = Table([("tolerance", 9, "s"), ("mean", 6, ".2f"), ("batch", 6, ".2f"), (f"{a.groups} groups", 8, ".2f"),
                   ("p99 body", 8, ".1f"), ("max", 4, "d"), ("s", 6, ".0f")])
    table.print_header()
    for tol in a.tolerances.split(","):
        t0 = time.perf_counter()
        its = np.stack([iterations(c, b, learned[i], a.duration, float(tol)) for i, (c, b) in enumerate(pairs)])
        batch = its.max(axis=0)
        grouped = np.max([its[g].max(axis=0) for g in groups], axis=0)
        row = dict(tolerance=float(tol), mean=float(its.mean()), batch=float(batch.mean()), groups=float(grouped.mean()),
                   p99_body=float(np.percentile(its.mean(axis=1), 99)), max=int(its.max()), seconds=time.perf_counter() - t0,
                   group_batch=[float(its[g].max(axis=0).mean()) for g in groups])
        res["rows"].append(row)
        table.print_row(tol, row["mean"], row["batch"], row["groups"], row["p99_body"], row["max"], row["seconds"])
        write_json(a.out, res)
        if a.lanes and "lanes" not in res:  # the first (the preset's) tolerance
            c, b = pairs[order[len(order) // 2]]
            one = np.stack([iterations(c, b, learned[i], a.duration, float(tol)) for i in range(len(pairs))])
            res["lanes"] = []
            for name, its_ in (("mixed bodies", its), (f"one body ({b.n_modules} modules, {c.terrain.name}), distinct controllers", one)):
                lane_rows = {}
                for k in [1] + [int(k) for k in a.lanes.split(",")]:
                    per = [its_[g].max(axis=0).mean() for g in np.array_split(np.arange(len(its_)), k)]
                    lane_rows[k] = dict(slowest=float(max(per)), mean=float(np.mean(per)))
                res["lanes"].append(dict(batch=name, body_step_mean=float(its_.mean()), lanes=lane_rows))
                print(f"{name}: body-step mean {its_.mean():.2f}; " + ", ".join(f"{k} lane{'s' * (k > 1)} {v['slowest']:.2f} (mean {v['mean']:.2f})"
                                                                             for k, v in lane_rows.items()), flush=True)
            write_json(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
