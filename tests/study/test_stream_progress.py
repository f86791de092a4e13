"""The stream's progress line (mjxevo.stream_progress): an ETA from a step-cost model that
neither goes to 0 nor gets absurd on a GPU (cost flat in the bodies) or on MuJoCo C (cost
growing with them), and how busy the device was recently beside since the start."""

import time

import pytest

from mjxevo.stream_progress import StreamProgress


class _Run:
    def __init__(self, steps_left, offspring=10):
        evolve = type("Evolve", (), {"offspring": offspring})()
        self.state = type("State", (), {"done": False, "cfg": type("Cfg", (), {"evolve": evolve})()})()
        self._steps, self.deferred = steps_left, False

    def remaining_steps(self):
        return self._steps

    def remaining_generations(self):
        return 1


def _stream(runs, device_seconds=0.0):
    stream = type("S", (), {"steps": 5, "evaluations": 20000, "last_rows": 900, "doing": lambda self: ""})()
    stream.runs, stream.device_seconds = runs, device_seconds
    return stream


# Wobbles of a few percent (no randomness in a test).
WOBBLE = [1.00, 1.02, 0.98, 1.01, 0.99, 1.03, 0.97, 1.00, 1.02, 0.98, 1.01, 0.99]


def test_eta_on_a_gpu_never_reads_zero():
    """A GPU's steps cost about the same whatever their bodies (24 s at 3,000-4,500 bodies;
    the first one 60 s: its compiles, and one later step 60 s: a template that grew); then
    90 runs in flight with 20 steps of 900 bodies left each: from the second step on, the
    ETA is near 20 x 24 s, never 0m00s.

    Catches the least-squares line this replaced (the slow steps tilt it: negative at 900
    bodies, clamped to 0, "ETA 0m00s" from the fourth line on, issue 29), a cost
    proportional to the bodies (900-body steps a fifth of the price: 5x short), a line
    through noise without a floor, and the first step's compiles taken for a step's cost."""
    progress = StreamProgress(quiet=True)
    progress.start = 0.0
    stream = _stream([_Run(20) for _ in range(90)])
    steps = [(4500, 60.0), (4500, 24.5), (4200, 23.5), (3900, 24.2), (3600, 23.8), (4500, 60.0), (3300, 24.7), (3000, 23.3),
             (3300, 24.0), (3600, 24.5), (3000, 23.5), (4200, 24.2), (3900, 23.8)]
    for k, (bodies, seconds) in enumerate(steps):
        progress.step_done(stream, bodies, seconds)
        eta = progress.eta(stream)
        assert eta > 0 and "ETA 0m00s" not in progress.line(stream, 600.0), k
        if k:
            assert 20 * 24.0 / 1.25 <= eta <= 20 * 24.0 * 1.25, (k, eta)
    progress.step_costs.clear()
    progress.step_costs.extend([(n, 24.0) for n, _ in steps])  # exactly flat: exactly its cost
    assert progress.step_cost(900) == pytest.approx(24.0)


def test_eta_on_mujoco_c_follows_the_bodies():
    """MuJoCo C's steps cost 2 s + 1 s per 300 bodies (900-4,500 bodies measured, the first
    one slow): a step of 900 bodies costs about 5 s and one of 300, below every measured
    size, about 3 s; the ETA of 90 runs with 20 such steps left is about 20 x 5 s.

    Catches a flat model (the steps' mean: 2x long at 900 bodies), a floor at the cheapest
    measured step (at 300 bodies 5 s for 3: 1.7x long), and a slope one slow step tilts."""
    progress = StreamProgress(quiet=True)
    progress.start = 0.0
    sizes = [4500, 4500, 3600, 2700, 1800, 900, 900, 1800, 2700, 3600, 900, 1800]
    progress.step_costs.extend([(4500, 40.0)] + [(n, (2 + n / 300) * w) for n, w in zip(sizes[1:], WOBBLE[1:])])
    assert progress.step_cost(900) == pytest.approx(5.0, rel=0.2)
    assert progress.step_cost(300) == pytest.approx(3.0, rel=0.2)
    assert progress.step_cost(4500) == pytest.approx(17.0, rel=0.2)
    eta = progress.eta(_stream([_Run(20) for _ in range(90)]))
    assert eta == pytest.approx(20 * 5.0, rel=0.2)


def test_device_busy_over_the_recent_window(monkeypatch):
    """100 s of set-up with the device idle, then 100 s of steps that keep it busy: since
    the start 50 %, over the recent (60-s) window 100 %.  Catches a recent share taken from
    the start, a window that is never trimmed, and device seconds read from the wrong end."""
    clock = [0.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    progress = StreamProgress(quiet=True, window=60.0)
    stream = _stream([_Run(20)])
    for t in range(0, 201, 10):
        clock[0] = float(t)
        stream.device_seconds = max(0.0, t - 100.0)
        progress.update(stream)
    line = progress.line(stream, 200.0)
    assert "device busy 50 % since start, 100 % over the last 1m" in line, line
