"""A run's progress on stderr: a line per generation, lines inside a long one, and the ETA."""

from __future__ import annotations

import sys
import time
from collections import deque


PROGRESS_EVERY_S = 10.0  # longest silence inside a generation
ETA_WINDOW = 5  # recent generations the ETA is measured over


class Progress:
    """Progress lines on stderr: one per generation, and inside a long generation one every
    PROGRESS_EVERY_S seconds with the evaluations done of its total (generation 0 of the
    paper's main job takes minutes).  The ETA comes from the time per body of the last
    ETA_WINDOW generations, leaving out generation 0 once a later one is measured (it has
    the whole initial population and the compiles), not from the average since the start."""

    def __init__(self, label: str, total_generations: int, quiet: bool, bodies_per_generation: int = 1, clock=time.perf_counter):
        self.label, self.total, self.quiet = label, total_generations, quiet
        self.bodies_per_generation = bodies_per_generation
        self.clock = clock
        self.recent: deque = deque(maxlen=ETA_WINDOW)  # (generation, wall_s, bodies)
        self.generation, self.planned, self.evaluated_now = 0, 0, 0
        self.started = self.last_line = clock()
        self.first = True

    def start_generation(self, generation: int, planned_evaluations: int) -> None:
        self.generation, self.planned, self.evaluated_now = generation, planned_evaluations, 0
        self.started = self.last_line = self.clock()
        if self.first and not self.quiet:  # the slowest one (compiles; generation 0: the whole population)
            print(f"[{self.label}] gen {generation}/{self.total}: {planned_evaluations:,} evaluations to do ...", file=sys.stderr, flush=True)
        self.first = False

    def evaluated(self, n: int) -> None:
        """``n`` more evaluations of the current generation are done."""
        self.evaluated_now += n
        now = self.clock()
        if self.quiet or now - self.last_line < PROGRESS_EVERY_S:
            return
        self.last_line = now
        pct = 100 * self.evaluated_now / max(1, self.planned)
        print(f"[{self.label}] gen {self.generation}/{self.total}: {self.evaluated_now:,}/{self.planned:,} evaluations ({pct:.0f}%) "
              f"in {hms(now - self.started)}", file=sys.stderr, flush=True)

    def eta(self, generation: int) -> float | None:
        """Seconds left after ``generation``, from recent generations' seconds per body."""
        later = [r for r in self.recent if r[0] > 0]
        window = later or list(self.recent)
        if not window:
            return None
        per_body = sum(w for _, w, _ in window) / max(1, sum(b for _, _, b in window))
        return per_body * self.bodies_per_generation * max(0, self.total - generation)

    def update(self, generation: int, evaluations: int, best: float, mean: float, evals_per_s: float,
               wall_s: float | None = None, bodies: int | None = None) -> None:
        if wall_s is None:
            wall_s = self.clock() - self.started
        self.recent.append((generation, wall_s, bodies or self.bodies_per_generation))
        if self.quiet:
            return
        eta = self.eta(generation)
        print(
            f"[{self.label}] gen {generation}/{self.total} | evals {evaluations:,} | best {best:.3f} m mean {mean:.3f} m "
            f"| {evals_per_s:.1f} evals/s | {wall_s:.1f} s | ETA {hms(eta) if eta is not None else '?'}",
            file=sys.stderr,
            flush=True,
        )


def hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"
