"""The lockstep path (`mjxevo.run`: runs of one group share every rollout) killed between two
runs' commits of one generation, on a template backend (MuJoCo Warp, its CPU device), resumes
to the uninterrupted runs, and keeps every row it had committed (issue 35).

The kill (`mjxevo.killpoints`: the third commit) leaves seed 0 at generation 1 and seed 1 at
generation 0.  The resume computes seed 1's generation 1 alone, in the template the growth
log gives it (grown at the same (generation, chunk) as uninterrupted), and never computes a
committed generation again.  (Where seed 1's own bodies had grown the template in that
generation, its template's context, seed 0's population with them, would be missing: the
one case the lockstep resume is not in phase; the stream has none.)
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("warp")

from mjxevo.run import main  # noqa: E402
from mjxevo.store import table_rows as _rows  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--env", "hills", "--budget", "1", "--seeds", "0-1", "--generations", "3", "--population", "4", "--offspring", "2",
        "--duration", "0.5", "--backend", "warp", "--workers", "1", "--quiet"]
RUNS = ["c1-s0", "c1-s1"]
# The template grows for the bodies it must hold only (no look-ahead), so that it grows at later generations too.
NO_LOOKAHEAD = ("from mjxevo.sim.templates.template_host import TemplateHost; "
                "TemplateHost.lookahead_adds = property(lambda self: 0, lambda self, value: None)")


def test_a_group_killed_between_two_runs_commits_resumes_in_phase(tmp_path, monkeypatch):
    """Catches a resume whose template does not start from the growths its generations made
    (the log not replayed: the template regrows for other populations, its log differs), and
    one that computes a committed generation of the run ahead again (its rows rewritten)."""
    from mjxevo.sim.templates.template_host import TemplateHost

    monkeypatch.setattr(TemplateHost, "lookahead_adds", property(lambda self: 0, lambda self, value: None), raising=False)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main([*ARGS, "--out", str(whole)]) == 0
    script = f"import sys; {NO_LOOKAHEAD}\nfrom mjxevo.run import main\nsys.exit(main({[*ARGS, '--out', str(killed)]!r}))"
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=dict(os.environ, MJXEVO_KILL_AT="commit:3"), capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
    at_kill = shutil.copytree(killed, tmp_path / "at-kill")
    assert [len(_rows(at_kill / n / "run.sqlite", True)["generations"]) for n in RUNS] == [2, 1]  # premise: two phases
    assert main(["--out", str(killed), "--resume", "--workers", "1", "--quiet"]) == 0
    from mjxevo.run import growths

    logged = [growths.read([d / n / "checkpoint" for n in RUNS]) for d in (killed, whole)]
    assert logged[0] == logged[1], logged  # the template grew as it grew uninterrupted, at the same (generation, chunk)
    for name in RUNS:
        got, want = _rows(killed / name / "run.sqlite", False), _rows(whole / name / "run.sqlite", False)
        for table in want:
            assert got[table] == want[table], (name, table)
        after = _rows(killed / name / "run.sqlite", True)
        for table, rows in _rows(at_kill / name / "run.sqlite", True).items():
            assert set(rows) <= set(after[table]), (name, table)
