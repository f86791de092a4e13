"""What the end-of-run physics audit (mjxevo.audit, issue 21) costs on evolved 30-s gaits.

Takes the top 10 of a run of bench/evolved-fidelity.json (issue 14: evolved under `euler`,
"f5-euler" there, budget 20, 5 generations) per terrain, and runs the audit's three checks
on them through `mjxevo.audit.jobs` / `run_jobs` on a one-process pool: the replay under the
run's physics (which must give the stored fitness), the same with the spawn 1e-6 m higher,
and `reference`.  Prints and writes the audit's metrics, with the CPU s per evaluation of
each check as measured in the process that ran it.

    python bench/bench_audit_cost.py --out bench/audit-cost-cpu.json
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo import audit  # noqa: E402
from mjxevo import config as C  # noqa: E402
from mjxevo.run import RunConfig  # noqa: E402
from mjxevo.sim.backends.cpu import CpuPool  # noqa: E402
from harness import add_evolved_source_args, evolved_runs, write_json  # noqa: E402  (bench/ on the path)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_evolved_source_args(p, ROOT, "audit-cost-cpu.json")
    a = p.parse_args()
    out = []
    for env, r, physics in evolved_runs(a):
        cand = np.array(r["cand"])
        top = np.argsort(-cand, kind="stable")[: audit.TOP]
        elites = [audit.Elite(int(i), k, r["genotypes"][i], tuple(r["params"][i]), float(cand[i])) for k, i in enumerate(top)]
        cfg = dict(RunConfig(terrain=C.TerrainConfig(env)).deterministic_dict(), physics_settings=physics)
        phys = audit.physics_of(cfg)
        jobs = audit.jobs(phys, elites)
        pool = CpuPool(phys.control, phys.fitness, phys.body.geometry.joint_range, workers=1)
        got = {c: audit.run_jobs(pool, jobs[c]) for c in audit.CHECKS}
        rows = [{"individual_id": e.individual_id, "rank": e.rank, "stored": e.stored, **{c: float(got[c][0][k]) for c in audit.CHECKS},
                 **{f"{c}_cpu_s": float(got[c][1][k]) for c in audit.CHECKS}} for k, e in enumerate(elites)]
        m = audit.metrics(rows)
        print(f"{env}: {audit.line(f'{a.preset} seed {a.seed}', m, audit.audit_settings(phys, audit.TOP))}; "
              f"CPU s per evaluation: reference {m['reference_cpu_s_per_eval']:.3f}, own {m['own_cpu_s_per_eval']:.3f}; "
              f"replay off by at most {m['max_replay_difference']:.2g} m", flush=True)
        out.append({"env": env, "seed": a.seed, "metrics": m, "rows": rows})
    write_json(a.out, {"bench": "audit_cost", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv),
                       "machine": f"{platform.node()} {platform.machine()}", "results": out})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
