"""What the bench scripts share: timing a callable, the result file, the printed table.

A bench script says what it measures (which bodies, which simulator, which batches) and
hands the rest here:

- `first_and_best`: the first call of a callable (it compiles, captures or warms caches)
  and the best of some later calls, in seconds;
- `write_json`: the result dict written as indented JSON, its folder made (scripts write
  after every row, so that a killed run keeps what it measured);
- `Table`: fixed-width columns, printed as a header and then one line per row, flushed so
  that a long bench shows its rows as they come.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path


def first_and_best(fn, repeats: int) -> tuple[float, float]:
    """(first call incl. compile/capture, best of ``repeats`` later calls) in seconds."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return first, best


def add_evolved_source_args(p, root: Path, out: str) -> None:
    """The flags of a bench that reads evolved runs from bench_evolved_fidelity's JSON
    (bench_audit_cost, bench_rescore_cost): the file, the runs' preset, seed and terrains, and
    ``--out`` (``out``: its default, a file name under bench/)."""
    p.add_argument("--source", type=Path, default=root / "bench" / "evolved-fidelity.json")
    p.add_argument("--preset", default="f5-euler", help="the runs' preset in --source (f5-euler = euler)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--envs", default="hills,flat")
    p.add_argument("--out", type=Path, default=root / "bench" / out)


def evolved_runs(a) -> list[tuple[str, dict, dict]]:
    """(terrain, run, the preset's physics settings) of each of ``a.envs``: the run of ``a.preset``
    and ``a.seed`` in ``a.source`` (`add_evolved_source_args`)."""
    d = json.loads(a.source.read_text())
    return [(env, next(r for r in d["runs"] if r["preset"] == a.preset and r["env"] == env and r["seed"] == a.seed), d["presets"][a.preset])
            for env in a.envs.split(",")]


def write_json(path: Path, result: dict, default=None) -> None:
    """``result`` as indented JSON at ``path`` (its folder made); ``default``: as json.dumps's."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=default))


class Table:
    """Columns of (title, width, format): a format of "" or "s" is text (left-aligned),
    any other (``"d"``, ``".3f"``) a right-aligned number."""

    def __init__(self, columns: list[tuple[str, int, str]]):
        self.columns = columns

    def header(self) -> str:
        return " ".join(f"{title:{width}}" if fmt in ("", "s") else f"{title:>{width}}" for title, width, fmt in self.columns)

    def line(self, *values) -> str:
        return " ".join(f"{v:{width}{fmt}}" for v, (_, width, fmt) in zip(values, self.columns))

    def print_header(self) -> None:
        print(self.header(), flush=True)

    def print_row(self, *values) -> None:
        print(self.line(*values), flush=True)
