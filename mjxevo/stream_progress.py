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
from typing import Protocol

import numpy as np

from mjxevo.run.progress import hms


class Stream(Protocol):
    """What a progress line reads of the stream it reports on (`mjxevo.stream.Stream`, which
    imports this module): its runs (`mjxevo.stream.StreamRun`) and its counters."""

    runs: list
    steps: int
    evaluations: int
    device_seconds: float
    last_rows: int

    @property
    def doing(self) -> str: ...

PROGRESS_INTERVAL = 10.0  # seconds between progress lines (and one whenever a run finishes)


class StreamProgress:
    """One line for the whole study: runs done / in flight, steps, evaluations per second,
    how busy the device was, and an ETA; every ``interval`` seconds (from a ticker thread,
    so lines come while a long first step or a compile is under way too) and whenever a run
    finishes.

    ETA: every live run's remaining sequential steps (one more per generation for a run
    whose generations start beside the rollouts), each step costing what the measured
    steps say a step of that many bodies costs (`step_cost`: a fixed cost per step and a
    cost per body, neither negative: a GPU's cost is nearly flat in the bodies, MuJoCo C's
    grows with them).  Device busy: the share of the time the backends' devices (or pools)
    worked, since the start and over the recent window.
    """

    def __init__(self, quiet: bool, interval: float = PROGRESS_INTERVAL, window: float = 120.0):
        self.quiet, self.interval, self.window = quiet, interval, window
        self.start = time.perf_counter()
        self.last_print = -np.inf
        self.history: deque[tuple[float, int, int]] = deque()  # (time, steps, evaluations)
        self.busy: deque[tuple[float, float]] = deque()  # (time, the stream's device seconds), the same window
        self.step_costs: deque[tuple[int, float]] = deque(maxlen=200)  # (bodies, seconds) of recent steps
        self.first_step: tuple[int, float] | None = None  # the first one (compiles, pool start): used only alone
        self._model: tuple[tuple, tuple[float, float]] | None = None  # (the step costs it was fitted to, (fixed, per body))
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

    def recent_busy(self) -> tuple[float, float] | None:
        """(the share of the recent window the devices were busy, the window's seconds), or
        None before two updates.  The stream adds a step's device seconds when the step
        ends, so the window runs from one update to the last: the steps that ended in it."""
        if len(self.busy) < 2:
            return None
        (t0, d0), (t1, d1) = self.busy[0], self.busy[-1]
        return ((d1 - d0) / (t1 - t0), t1 - t0) if t1 > t0 else None

    def step_done(self, stream: "Stream", bodies: int, seconds: float) -> None:
        if self.first_step is None and not self.step_costs:
            self.first_step = (bodies, seconds)  # its compiles (a GPU's programs, C's pool) are no step's cost
        else:
            self.step_costs.append((bodies, seconds))
        self.update(stream)

    def update(self, stream: "Stream", force: bool = False) -> str | None:
        now = time.perf_counter()
        self.history.append((now, stream.steps, stream.evaluations))
        while len(self.history) > 2 and now - self.history[1][0] > self.window:
            self.history.popleft()
        self.busy.append((now, float(getattr(stream, "device_seconds", 0.0))))
        while len(self.busy) > 2 and now - self.busy[1][0] > self.window:
            self.busy.popleft()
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
        """Seconds of a step of ``bodies`` bodies, from the recent steps (None: none yet):
        a fixed cost per step plus a cost per body, neither negative (`cost_model`), so a
        step of bodies never costs 0, nor less than the fixed cost measured steps show.  The
        stream's first step (its compiles) counts only while it is the only one."""
        costs = self.step_costs or ([self.first_step] if self.first_step is not None else [])
        if not costs:
            return None
        n, t = np.array(costs, float).T
        if len(n) < 3 or np.ptp(n) == 0:
            return float(t.mean())
        key = tuple(self.step_costs)
        if self._model is None or self._model[0] != key:
            self._model = (key, cost_model(n, t))
        fixed, per_body = self._model[1]
        return fixed + per_body * max(bodies, 0.0)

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
        busy = f"device busy {100 * stream.device_seconds / elapsed:.0f} % since start"
        recent = self.recent_busy()
        if recent is not None:
            busy += f", {100 * recent[0]:.0f} % over the last {hms(recent[1])}"
        doing = stream.doing()
        return (
            f"[stream] runs {done}/{len(stream.runs)} done, {len(live)} in flight | step {stream.steps:,} "
            f"({s_per_step:.2f} s/step, {stream.last_rows} bodies) | evals {stream.evaluations:,} ({evals_per_s:,.1f}/s) "
            f"| {busy} | elapsed {hms(now - self.start)} | ETA {hms(eta) if eta is not None else '?'}"
            + (f" | now: {doing}" if doing else "")
        )


def cost_model(bodies: np.ndarray, seconds: np.ndarray) -> tuple[float, float]:
    """(fixed seconds per step, seconds per body) through measured steps, neither negative.

    The cost per body is Theil-Sen's slope (the median of the slopes between pairs of steps
    of different sizes), so that one slow step (the first one's compile, a generation's
    host work) does not tilt the line: a least-squares line through GPU steps of 3,000-4,500
    bodies that cost about the same went negative at 900 bodies (issue 29).  The fixed cost
    is the median of what the steps leave over.  Where that is negative (steps that look
    dearer than their bodies: no backend is), the cost is proportional to the bodies, at
    the steps' median cost per body.  So a GPU's steps (flat) give a flat cost, MuJoCo C's
    (growing) a line, and a step of fewer bodies than any measured one costs at least the
    fixed cost (a GPU's: what its steps cost) or, with none, its bodies at the measured cost
    per body: never 0."""
    n, t = np.asarray(bodies, float), np.asarray(seconds, float)
    i, j = np.triu_indices(len(n), 1)
    apart = n[i] != n[j]
    per_body = max(float(np.median((t[j] - t[i])[apart] / (n[j] - n[i])[apart])), 0.0) if apart.any() else 0.0
    fixed = float(np.median(t - per_body * n))
    if fixed < 0:
        fixed, per_body = 0.0, float(np.median(t / np.maximum(n, 1.0)))
    return fixed, per_body
