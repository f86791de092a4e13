"""What contact and constraint capacity a study's bodies need (issue 29 item 3: "contact and
constraint capacity fitted per template"), on MuJoCo C.

MuJoCo Warp sizes its buffers per world: ``njmax`` constraint rows (4 per contact of the
physics' ``max_contacts``, 32, plus joints and dofs: ~190 for today's template) and a contact
pool of ``max_contacts`` x worlds; the solver's row kernels launch over worlds x njmax.  For
every --stride-th of the first --bodies initial bodies of --study (random controllers), this
records the most contacts (``ncon``) and constraint rows (``nefc``) the body holds at any
physics step of --duration s, and prints their distribution.

    python bench/bench_capacity.py --bodies 900 --stride 3 --duration 3 --out bench/capacity-cpu.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import platform
import sys
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402


def peaks(cfg, body, learned, duration: float) -> tuple[int, int]:
    """The most contacts and constraint rows of one body's rollout (MuJoCo C)."""
    from bench_solver_iterations import physics_steps

    ncon = nefc = 0
    for d in physics_steps(cfg, body, learned, duration):
        ncon, nefc = max(ncon, d.ncon), max(nefc, d.nefc)
    return ncon, nefc


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--bodies", type=int, default=900)
    p.add_argument("--stride", type=int, default=3)
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "capacity-cpu.json")
    a = p.parse_args()
    import bench_classes

    pairs = bench_classes.study_bodies(a.study, a.bodies)[:: a.stride]
    learned = np.random.default_rng(0).random((len(pairs), 40))
    got = np.array([peaks(c, b, learned[i], a.duration) for i, (c, b) in enumerate(pairs)])
    res = dict(bench="capacity", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:], bodies=len(pairs), rows=[])
    table = Table([("per body, most", 16, "s"), ("median", 7, ".0f"), ("p90", 6, ".0f"), ("p99", 6, ".0f"), ("max", 6, "d")])
    table.print_header()
    for k, name in enumerate(("contacts", "constraint rows")):
        v = got[:, k]
        row = dict(what=name, median=float(np.median(v)), p90=float(np.percentile(v, 90)), p99=float(np.percentile(v, 99)), max=int(v.max()))
        res["rows"].append(row)
        table.print_row(name, row["median"], row["p90"], row["p99"], row["max"])
    write_json(a.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
