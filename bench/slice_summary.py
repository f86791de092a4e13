"""What a time-boxed slice of a study did: per run, generations done and evaluations; overall
evaluations per second of the slice (issue 11's "measured slice of a study").

    python bench/slice_summary.py /tmp/slice --seconds 300 --out slice.json

Reads the run databases read-only (the study may have been killed mid-step: only committed
generations count).  Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
from pathlib import Path

import numpy as np


def run_rows(study: Path) -> list[dict]:
    rows = []
    for db in sorted(study.glob("*/*/run.sqlite")):
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        gens = con.execute("SELECT COUNT(*), COALESCE(SUM(evaluations), 0), MAX(best_fitness) FROM generations").fetchone()
        timing = con.execute("SELECT generation, wall_s FROM timing ORDER BY generation").fetchall()
        con.close()
        steady = [w for g, w in timing if g > 0]
        rows.append(dict(run=f"{db.parent.parent.name}/{db.parent.name}", generations=gens[0], evaluations=int(gens[1]), best_fitness=gens[2],
                         generation0_wall_s=next((w for g, w in timing if g == 0), None),
                         steady_generation_wall_s=(sum(steady) / len(steady)) if steady else None))
    return rows


def progress_from_log(text: str) -> dict:
    """From a study's progress lines: when the first came, the largest gap between two, and
    the device's busy share and the stream's rate on the last one."""
    import re

    lines = [l for l in text.splitlines() if l.startswith("[stream]")]
    elapsed = []
    for l in lines:
        m = re.search(r"elapsed (?:(\d+)h)?(\d+)m(\d+)s", l)
        if m:
            elapsed.append(int(m.group(1) or 0) * 3600 + int(m.group(2)) * 60 + int(m.group(3)))
    out: dict = {"progress_lines": len(lines)}
    if elapsed:
        out.update(first_line_s=elapsed[0], largest_gap_s=int(np.diff(elapsed).max()) if len(elapsed) > 1 else None)
    busy = [float(m.group(1)) for l in lines if (m := re.search(r"device busy (\d+) %", l))]
    if busy:
        out["device_busy_percent_last_line"] = busy[-1]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", type=Path)
    p.add_argument("--seconds", type=float, required=True, help="wall time the slice ran")
    p.add_argument("--log", type=Path, help="the study's stderr: its last progress line gives the device's busy share")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    rows = run_rows(a.study)
    evaluations = sum(r["evaluations"] for r in rows)
    print(f"{'run':28s} {'gens':>5s} {'evals':>7s} {'gen0 s':>8s} {'steady s/gen':>12s}")
    for r in rows:
        g0 = "" if r["generation0_wall_s"] is None else f"{r['generation0_wall_s']:.1f}"
        st = "" if r["steady_generation_wall_s"] is None else f"{r['steady_generation_wall_s']:.1f}"
        print(f"{r['run']:28s} {r['generations']:5d} {r['evaluations']:7d} {g0:>8s} {st:>12s}")
    summary = dict(runs=len(rows), runs_with_a_generation=sum(r["generations"] > 0 for r in rows), evaluations=evaluations,
                   seconds=a.seconds, committed_evaluations_per_s=evaluations / a.seconds)
    if a.log is not None and a.log.exists():
        summary.update(progress_from_log(a.log.read_text()))
    print(json.dumps(summary))
    if a.out:
        a.out.write_text(json.dumps(dict(summary=summary, runs=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
