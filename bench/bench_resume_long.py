"""A long B=1 run killed with kill -9 and resumed gives the uninterrupted run's database
(issue 13's check, kept by issue 35): one digest of every table but timing.

    python bench/bench_resume_long.py --generations 3000 --out /tmp/resume-long

The run (`python -m mjxevo.run`, MuJoCo C, population 4, offspring 2, 0.2-s evaluations)
runs uninterrupted, then again, killed with SIGKILL from outside once ``--kill-at`` of its
generations are committed (a kill at whatever the process is doing then), and resumed with
``--resume``.  Prints both digests, the generations at the kill and the times, and exits 1
where the digests differ or a committed row of the killed run was changed by its resume.
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from mjxevo.store import table_rows as rows



def digest(db: Path) -> str:
    return hashlib.sha256(repr(sorted(rows(db, timing=False).items())).encode()).hexdigest()


def generations(db: Path) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
            return c.execute("SELECT COUNT(*) FROM generations").fetchone()[0]
    except sqlite3.Error:
        return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--generations", type=int, default=3000)
    p.add_argument("--kill-at", type=int, default=None, help="committed generations at the kill (default: half)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    kill_at = a.kill_at or a.generations // 2
    args = [sys.executable, "-m", "mjxevo.run", "--budget", "1", "--generations", str(a.generations - 1), "--population", "4",
            "--offspring", "2", "--duration", "0.2", "--backend", "mujoco", "--workers", "1", "--quiet"]
    shutil.rmtree(a.out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run([*args, "--out", str(a.out / "whole")], check=True)
    t_whole = time.perf_counter() - t0
    killed = a.out / "killed"
    db = killed / "c1-s0" / "run.sqlite"
    proc = subprocess.Popen([*args, "--out", str(killed)])
    while generations(db) < kill_at and proc.poll() is None:
        time.sleep(0.01)
    if proc.poll() is not None:
        print("the run ended before the kill", file=sys.stderr)
        return 1
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    shutil.copytree(killed, a.out / "at-kill")
    at_kill = generations(db)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mjxevo.run", "--out", str(killed), "--resume", "--workers", "1", "--quiet"], check=True)
    t_resume = time.perf_counter() - t0
    whole, resumed = digest(a.out / "whole" / "c1-s0" / "run.sqlite"), digest(db)
    before, after = rows(a.out / "at-kill" / "c1-s0" / "run.sqlite", True), rows(db, True)
    lost = {t: len(set(r) - set(after[t])) for t, r in before.items() if set(r) - set(after[t])}
    print(f"{a.generations} generations: uninterrupted {whole} ({t_whole:.0f} s); killed at {at_kill} committed, resumed {resumed} "
          f"({t_resume:.0f} s); committed rows changed or lost by the resume: {lost or 'none'}")
    return 0 if whole == resumed and not lost else 1


if __name__ == "__main__":
    sys.exit(main())
