"""A stream's progress on stderr: one line for the whole study, from a ticker thread.

Owns what a study prints while its stream runs (runs done and in flight, steps,
evaluations per second, how busy the device was, the ETA) and the ETA's model of a step's
cost; mjxevo.stream reports its steps to it.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from mjxevo.run.progress import hms

if TYPE_CHECKING:  # annotations only: the stream reports to this module
    from mjxevo.stream import Stream

PROGRESS_INTERVAL = 10.0  # seconds between progress lines (and one whenever a run finishes)


class StreamProgress:
    """One line for the whole study: runs done / in flight, steps, evaluations per second,
    how busy the device was, and an ETA; every ``interval`` seconds (from a ticker thread,
    so lines come while a long first step or a compile is under way too) and whenever a run
    finishes.

    ETA: every live run's remaining sequential steps (one more per generation for a run
    whose generations start beside the rollouts), each step costing what the measured
    steps say a step of that many bodies costs (a line fitted to the recent steps' bodies
    and seconds: a GPU's cost is nearly flat in the bodies, MuJoCo C's grows with them).
    """

    def __init__(self, quiet: bool, interval: float = PROGRESS_INTERVAL, window: float = 120.0):
        self.quiet, self.interval, self.window = quiet, interval, window
        self.start = time.perf_counter()
        self.last_print = -np.inf
        self.history: deque[tuple[float, int, int]] = deque()  # (time, steps, evaluations)
        self.step_costs: deque[tuple[int, float]] = deque(maxlen=200)  # (bodies, seconds) of recent steps
        self._ticker: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.stream: "Stream | None" = None  # None while the study is being set up
        self.setup = "setting up"  # what the set-up is doing (before there is a stream)

    def rates(self) -> tuple[float, float]:
        """(evaluations per second, seconds per step) over the recent window."""
        if len(self.history) < 2:
            return 0.0, 0.0
        (t0, s0, e0), (t1, s1, e1) = self.history[0], self.history[-1]
        dt = max(t1 - t0, 1e-9)
        return (e1 - e0) / dt, dt / max(s1 - s0, 1)

    def step_done(self, stream: "Stream", bodies: int, seconds: float) -> None:
        self.step_costs.append((bodies, seconds))
        self.update(stream)

    def update(self, stream: "Stream", force: bool = False) -> str | None:
        now = time.perf_counter()
        self.history.append((now, stream.steps, stream.evaluations))
        while len(self.history) > 2 and now - self.history[1][0] > self.window:
            self.history.popleft()
        return self._maybe_print(stream, force)

    def _maybe_print(self, stream: "Stream | None", force: bool = False) -> str | None:
        with self._lock:
            now = time.perf_counter()
            if self.quiet or (not force and now - self.last_print < self.interval):
                return None
            self.last_print = now
            line = self.line(stream, now) if stream is not None else f"[stream] {self.setup} | elapsed {hms(now - self.start)}"
        print(line, file=sys.stderr, flush=True)
        return line

    def start_ticker(self) -> None:
        """A line at least every ``interval`` seconds, whatever the main thread is doing (the
        set-up, a compile, a long first step)."""
        if self.quiet or self._ticker is not None:
            return
        self.last_print = time.perf_counter() - self.interval + min(self.interval, 5.0)  # the first line within 5 s

        def tick():
            while not self._stop.wait(min(1.0, self.interval / 4)):
                self._maybe_print(self.stream)

        self._ticker = threading.Thread(target=tick, name="progress", daemon=True)
        self._ticker.start()

    def stop(self) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()

    def step_cost(self, bodies: float) -> float | None:
        """Seconds of a step of ``bodies`` bodies, from the recent steps (None: none yet)."""
        if not self.step_costs:
            return None
        n, t = np.array(self.step_costs, float).T
        if len(n) < 3 or np.ptp(n) == 0:
            return float(t.mean())
        slope, icpt = np.polyfit(n, t, 1)
        slope = max(slope, 0.0)
        icpt = float(np.mean(t - slope * n))  # the line through the mean, slope kept >= 0
        return max(icpt + slope * bodies, 0.0)

    def eta(self, stream: "Stream") -> float | None:
        """Seconds left: the remaining steps replayed with the measured cost per step size."""
        runs = [r for r in stream.runs if not r.state.done]
        if self.step_cost(1) is None:
            return None
        # Each run: its steps left (one more a generation when its generations start beside
        # the rollouts) and the bodies it has in each of them (on average).
        spans = []
        for r in runs:
            steps = r.remaining_steps()
            if steps <= 0:
                continue
            span = steps + (r.remaining_generations() if r.deferred else 0)
            spans.append((span, r.state.cfg.evolve.offspring * steps / span))
        if not spans:
            return 0.0
        spans.sort()
        seconds, done = 0.0, 0
        bodies = sum(w for _, w in spans)
        for span, w in spans:
            if span > done:
                seconds += (span - done) * self.step_cost(bodies)
                done = span
            bodies -= w
        return seconds

    def line(self, stream: "Stream", now: float) -> str:
        evals_per_s, s_per_step = self.rates()
        live = [r for r in stream.runs if not r.state.done]
        done = len(stream.runs) - len(live)
        eta = self.eta(stream)
        elapsed = max(now - self.start, 1e-9)
        busy = f"device busy {100 * stream.device_seconds / elapsed:.0f} %"
        doing = stream.doing()
        return (
            f"[stream] runs {done}/{len(stream.runs)} done, {len(live)} in flight | step {stream.steps:,} "
            f"({s_per_step:.2f} s/step, {stream.last_rows} bodies) | evals {stream.evaluations:,} ({evals_per_s:,.1f}/s) "
            f"| {busy} | elapsed {hms(now - self.start)} | ETA {hms(eta) if eta is not None else '?'}"
            + (f" | now: {doing}" if doing else "")
        )
