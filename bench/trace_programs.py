"""Run a module (``python bench/trace_programs.py -m mjxevo.study STUDY --out DIR``) with a line on
stderr for every MuJoCo Warp program it builds: when, for how many worlds and which template
(nv, geoms, bodies), how long the build took and how many Warp kernel modules it loaded
(compiled or read from the kernel cache).  A program build in the middle of a study is a stall
the progress line only shows as a long "now: step N" (issue 37 item 5).
"""

from __future__ import annotations

import runpy
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    if len(sys.argv) < 3 or sys.argv[1] != "-m":
        print(__doc__, file=sys.stderr)
        return 2
    import mjxevo.sim.backends.warp_program as WP  # Warp: only when a program is traced, loaded late on purpose

    start = time.perf_counter()
    build = WP.Program.__init__

    def traced(self, layout, n_hinges, nworld, sim, *args, **kwargs):
        loads, t = WP.module_loads(), time.perf_counter()
        build(self, layout, n_hinges, nworld, sim, *args, **kwargs)
        m = layout.reference
        print(f"[program] at {t - start:.1f} s: {nworld} worlds, nv {m.nv}, {m.ngeom} geoms, {m.nbody} bodies, "
              f"built in {time.perf_counter() - t:.1f} s, {WP.module_loads() - loads} kernel modules loaded", file=sys.stderr, flush=True)

    WP.Program.__init__ = traced
    module, sys.argv = sys.argv[2], [sys.argv[2]] + sys.argv[3:]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
