"""Long-run health: per-generation wall time and resident memory stay flat over many generations.

    python bench/bench_soak.py --generations 400 --out bench/soak.json

Runs the main job in-process (budget 1, small population, short evaluations, MuJoCo C
backend) and samples wall time per generation (from the run database's timing table) and
the process's resident set size every ``--every`` generations.  Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import write_json  # noqa: E402  (bench/ on the path)


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--generations", type=int, default=400)
    p.add_argument("--every", type=int, default=50)
    p.add_argument("--backend", default="mujoco")
    p.add_argument("--out", type=Path, default=Path("bench/soak.json"))
    a = p.parse_args()
    from mjxevo.run import main as run_main

    folder = Path(tempfile.mkdtemp(prefix="soak-"))
    samples = []
    done = threading.Event()

    def sample():
        db = folder / "c1-s0" / "run.sqlite"
        while not done.is_set():
            if db.exists():
                try:
                    with sqlite3.connect(db, timeout=1) as c:
                        g = c.execute("SELECT MAX(generation) FROM generations").fetchone()[0]
                except sqlite3.Error:
                    g = None
                if g is not None and (not samples or g >= samples[-1]["generation"] + a.every):
                    samples.append({"generation": g, "rss_mib": rss_mib(), "t": time.perf_counter()})
            time.sleep(0.2)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    t0 = time.perf_counter()
    rc = run_main(["--env", "flat", "--budget", "1", "--generations", str(a.generations), "--population", "20", "--offspring", "10",
                   "--duration", "2", "--backend", a.backend, "--out", str(folder), "--quiet"])
    done.set()
    t.join()
    with sqlite3.connect(folder / "c1-s0" / "run.sqlite") as c:
        walls = [w for (w,) in c.execute("SELECT wall_s FROM timing ORDER BY generation")]
    n = len(walls)
    q = max(1, n // 4)
    first, last = sum(walls[1 : q + 1]) / q, sum(walls[-q:]) / q
    result = {"bench": "soak", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "generations": a.generations, "rc": rc,
              "total_s": time.perf_counter() - t0, "mean_wall_first_quarter_s": first, "mean_wall_last_quarter_s": last,
              "rss_samples": samples}
    print(f"{'generation':>10} {'RSS MiB':>8}")
    for s in samples:
        print(f"{s['generation']:10d} {s['rss_mib']:8.1f}")
    print(f"mean wall per generation: first quarter {first:.3f} s, last quarter {last:.3f} s")
    write_json(a.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
