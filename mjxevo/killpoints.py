"""Named points where a test can have this process killed with SIGKILL, without timing.

A resume must give the uninterrupted study whatever write a kill lands between (issue 35).
A test that polls the databases and kills when it sees a commit lands wherever the process
happens to be, so the kills that hurt (between a commit and what follows it, mid-audit, in a
compile) are reached by chance or never.  Instead the code says where those places are::

    killpoints.reached("commit")   # a generation's transaction is on disk, nothing after it yet

and a test sets ``MJXEVO_KILL_AT="commit:5"``: the 5th time this process reaches ``commit`` it
kills itself with SIGKILL (the same as ``kill -9`` from outside: no handler, no flush, no
atexit).  Several points may be given, comma-separated (``"commit:5,audit-job:2"``); the first
that is reached its number of times kills.  Unset (every real run), `reached` is one dict
lookup.  The points, and what has just happened when they are reached:

- ``commit``: a generation's database transaction (the writer thread, or the lockstep path);
- ``growth``: a template growth's record is on disk, before the rollout that uses it;
- ``audit-job``: one simulation of a run's end-of-run audit (mid-audit);
- ``audit-stored``: a run's audit is stored;
- ``calibration``: one timing of a calibration (`mjxevo.sim.calibrate`);
- ``first-step``: a stream's first rollout was handed to its backend;
- ``compile``: a MuJoCo Warp program was built (its kernels compiled or loaded), before it
  ran (the first step's compile).
"""

from __future__ import annotations

import os
import signal
import threading

ENV = "MJXEVO_KILL_AT"


def _parse(text: str) -> dict[str, int]:
    """``"name:n,name:n"`` -> {name: n}; a bare name means its first time."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, count = part.partition(":")
        out[name] = int(count or 1)
    return out


_targets = _parse(os.environ.get(ENV, ""))
_counts: dict[str, int] = {}
_lock = threading.Lock()  # the writer thread and the main thread both reach points


def reached(name: str) -> None:
    """Count a pass through ``name``; SIGKILL this process at the pass ``MJXEVO_KILL_AT`` names."""
    if name not in _targets:
        return
    with _lock:
        _counts[name] = _counts.get(name, 0) + 1
        if _counts[name] == _targets[name]:
            os.kill(os.getpid(), signal.SIGKILL)
