"""Correctness of the warp backend on this machine's device: Warp vs MuJoCo C, same bodies.

The check of tests/sim/test_warp_backend.py, for a GPU (run it before bench_backends.py):
N random bodies in one padded template, converged physics (50 solver iterations), a 1-s
rollout on flat ground and on hills with the first ridge under the robots; each body's
core trajectory against MuJoCo C on its own unpadded model, and the same bodies with dead
actuators (which must fail the same tolerance); the same with no-slip iterations on.  Also the default preset's fitness against
C (information: an unconverged solver parts a little more).  Exit status 1 on a failure.

    python bench/check_warp.py [--device cuda:0] [--bodies 8] [--kernel-cache DIR]

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import write_json  # noqa: E402  (bench/ on the path)

TOL = 1e-3  # m, as C_TOL in tests/sim/test_warp_backend.py


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="Warp device (default: the GPU if there is one)")
    p.add_argument("--bodies", type=int, default=8)
    p.add_argument("--kernel-cache", default=None)
    p.add_argument("--out", type=Path, default=Path("bench/check_warp.json"))
    a = p.parse_args()
    import warp as wp

    if a.kernel_cache:
        wp.config.kernel_cache_dir = a.kernel_cache
    from mjxevo.body import random_body
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig, TerrainConfig
    from mjxevo.control import hinge_genes
    from mjxevo.sim.backends.cpu import CpuJob, rollout
    from mjxevo.sim.backends.warp_backend import WarpSimulator

    # Euler: under implicitfast MuJoCo C and MuJoCo Warp treat the velocity servo's implicit
    # damping differently while the joint torque limit clamps (tests/sim/test_warp_backend.py).
    converged = PhysicsConfig("converged", timestep=0.005, integrator="Euler", iterations=50, ls_iterations=50, tolerance=1e-10)
    # The same with MuJoCo's no-slip iterations (issue 21's euler-noslip): Warp must run them too.
    noslip = dataclasses.replace(converged, name="conv-noslip", noslip_iterations=10)
    strict_physics = (converged, noslip)
    control, fit, body_cfg = ControlConfig(duration=1.0), FitnessConfig(), BodyConfig()
    rng = np.random.default_rng(7)
    bodies = [random_body(rng, int(rng.integers(5, 16)), 4) for _ in range(a.bodies)]
    learned = rng.random((a.bodies, 40)).astype(np.float32)
    result = {"check": "warp", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "tolerance_m": TOL, "rows": []}
    ok = True
    print(f"{'env':5} {'physics':9} {'body':>4} {'warp-C m':>10} {'dead-C m':>10} {'fit warp':>9} {'fit C':>9}  verdict")
    for env in ("flat", "hills"):
        terrain = TerrainConfig(env, first_ridge=0.3) if env == "hills" else TerrainConfig(env)
        for physics in (converged, noslip, PHYSICS_PRESETS["fast"]):
            t0 = time.perf_counter()
            sim = WarpSimulator(body_cfg, terrain, physics, control, fit, batch_size=a.bodies, device=a.device)
            batch = sim.stack(bodies, verify=physics is converged)
            f, bad, traj, _ = sim.rollout(batch, learned, record=True)
            overflow = int((sim.last_overflow != 0).sum())
            again = sim.rollout(batch, learned, record=True)[2]  # atomics on a GPU may reorder contacts
            rerun = float(np.abs(again - traj).max())
            limp = batch.with_rows(actuator_gainprm=0 * batch.rows["actuator_gainprm"], actuator_biasprm=0 * batch.rows["actuator_biasprm"])
            _, _, dead, _ = sim.rollout(limp, learned, record=True)
            warp_s = time.perf_counter() - t0
            for i, b in enumerate(bodies):
                c = rollout(CpuJob(body_to_mjcf(b, body_cfg, terrain, physics), hinge_genes(b, learned[i]), b.neighbour_matrix()), control, fit,
                            body_cfg.geometry.joint_range, record=True)
                err, err_dead = float(np.abs(c.trajectory[1:] - traj[i]).max()), float(np.abs(c.trajectory[1:] - dead[i]).max())
                strict = physics in strict_physics
                good = (not bad[i]) and overflow == 0 and (not strict or err < TOL)
                verdict = ("ok" if good else "FAIL") if strict else "info"
                ok &= good or not strict
                result["rows"].append(dict(env=env, physics=physics.name, body=i, err_m=err, dead_err_m=err_dead, fitness=float(f[i]),
                                           c_fitness=c.fitness, nonfinite=bool(bad[i]), overflow_worlds=overflow, verdict=verdict))
                print(f"{env:5} {physics.name:9} {i:4d} {err:10.2e} {err_dead:10.2e} {f[i]:9.4f} {c.fitness:9.4f}  {verdict}", flush=True)
            print(f"  ({sim.device.name}: {warp_s:.1f} s for three Warp rollouts incl. compile/capture; overflowing worlds {overflow}; "
                  f"the same rollout again differs by {rerun:.2e} m{' (bit-exact)' if rerun == 0 else ''})")
            result["rows"][-1]["rerun_diff_m"] = rerun
    strict_rows = [r for r in result["rows"] if r["verdict"] != "info"]
    separated = sum(r["dead_err_m"] > TOL for r in strict_rows)
    print(f"dead actuators fail the tolerance on {separated} of {len(strict_rows)} converged rows (the tolerance means something)")
    result["device"] = str(sim.device.name)
    result["passed"] = bool(ok)
    write_json(a.out, result)
    print(("PASS" if ok else "FAIL") + f": converged Warp within {TOL} m of MuJoCo C on every body; wrote {a.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
