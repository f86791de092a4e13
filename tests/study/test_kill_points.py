"""A study killed with SIGKILL wherever it hurts, resumed, killed again, ... gives the
uninterrupted study's databases, and keeps every row it had committed at every kill (issue 35).

The kills land at named points (`mjxevo.killpoints`, set through ``MJXEVO_KILL_AT``), not
at a time, so each lands where it is meant to on any machine:

- during the calibration of a hybrid study (before anything is stored);
- during the first step's compile (a MuJoCo Warp program built, nothing run on it; MuJoCo C:
  its first rollout handed out);
- after a generation's commit, with the runs of one template at different generations
  (budget 1 runs commit every step, budget 3 runs every few);
- after the study's last generation commit, before any audit of it is stored;
- mid-audit.

One chain per backend (MuJoCo C, `warp` on Warp's CPU device, `hybrid`): each kill is resumed
by the next command, which is killed at the next point; the last resume runs to the end.  The
template backends run with no look-ahead in their template's growth (`NO_LOOKAHEAD`), so
that the template grows at several generations, after commits: a resume then has growths to
reproduce.

Checked at the end: every table of every run equals the uninterrupted study's, the audit
tables included (only timing columns left out), and every row of every copy taken at a kill
is still there, unchanged in every column (timing too: a generation computed again would
write another wall time).
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from mjxevo import study
from mjxevo.store import table_rows as _rows

ROOT = Path(__file__).resolve().parents[2]
RUNS = [f"{env}-b{b}/c1-s0" for env in ("flat", "hills") for b in (1, 3)]
GENERATIONS = 3
STUDY = f"""name = "kills"
envs = ["flat", "hills"]
budgets = [1, 3]
controllers = [1]
seeds = "0"
generations = {GENERATIONS}
population = 4
offspring = 2
duration = 0.5
backend = "BACKEND"
workers = 1

[terrain]
first_ridge = 0.3
"""
COMMITS = len(RUNS) * (GENERATIONS + 1)
# The template grows for the bodies it must hold only (no look-ahead of their mutations), so
# that it grows again at later generations, each growth between commits.
NO_LOOKAHEAD = ("from mjxevo.sim.templates.template_host import TemplateHost; "
                "TemplateHost.lookahead_adds = property(lambda self: 0, lambda self, value: None)")
# The hybrid's calibration "measures" fixed figures (tests/sim/test_hybrid.py): 30 % of each handle on Warp.
FIGURES = {"mujoco": {"s_per_body": 1.0}, "warp": {"a": 0.0, "b": 7 / 3}}
OTHER_FIGURES = {"mujoco": {"s_per_body": 1.0}, "warp": {"a": 100.0, "b": 1.0}}  # a slow GPU: every body on C
CALIBRATED = f"from mjxevo.sim import calibrate; calibrate.measure = lambda *a, **k: {FIGURES!r}"


def _preamble(backend: str) -> str:
    return {"mujoco": "", "warp": NO_LOOKAHEAD, "hybrid": f"{NO_LOOKAHEAD}; {CALIBRATED}"}[backend]


def _committed(out: Path) -> dict[str, int]:
    """Committed generations per run; -1 where a run has no database yet."""
    got = {}
    for name in RUNS:
        db = out / name / "run.sqlite"
        got[name] = len(_rows(db, timing=True).get("generations", [])) - 1 if db.exists() else -1
    return got


def _audited(out: Path) -> int:
    return sum(bool(_rows(out / n / "run.sqlite", True).get("audit_runs")) for n in RUNS if (out / n / "run.sqlite").exists())


def _kill_at(backend: str, toml: Path, out: Path, point: str, resume: bool) -> None:
    """The study (``resume``: resumed) in a subprocess that SIGKILLs itself at ``point``."""
    argv = [str(toml), "--out", str(out), "--quiet"] + (["--resume"] if resume else [])
    script = f"import sys; {_preamble(backend)}\nfrom mjxevo import study\nsys.exit(study.main({argv!r}))"
    env = dict(os.environ, MJXEVO_KILL_AT=point, PYTHONUNBUFFERED="1")
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == -signal.SIGKILL, f"{backend} {point}: exit {p.returncode}, the kill point was not reached\n{p.stderr[-3000:]}"


def _chain(backend: str, tmp_path: Path, monkeypatch) -> tuple[Path, list[Path]]:
    """The study killed at every point of the chain, resumed after each kill, and resumed to
    its end; returns its folder and the copies taken at the kills."""
    toml = tmp_path / "kills.toml"
    toml.write_text(STUDY.replace("BACKEND", backend))
    out = tmp_path / "killed"
    copies = []

    def kill(point: str) -> dict[str, int]:
        _kill_at(backend, toml, out, point, resume=bool(copies))
        copies.append(shutil.copytree(out, tmp_path / f"at-kill-{len(copies)}"))
        return _committed(out)

    if backend == "hybrid":
        assert max(kill("calibration").values()) == -1  # premise: killed before any run was made
    assert max(kill("compile" if backend != "mujoco" else "first-step").values()) == -1  # premise: before the first commit
    at = kill("commit:3")
    assert sum(g + 1 for g in at.values()) == 3 and len({at["flat-b1/c1-s0"], at["hills-b1/c1-s0"]}) == 2, at  # one template, two phases
    at = kill("commit:4")  # the resume computes only what no database held: its 4th commit is the 7th
    assert sum(g + 1 for g in at.values()) == 7, at
    last = COMMITS - sum(g + 1 for g in at.values())
    at = kill(f"commit:{last}")  # the study's last generation commit
    assert all(g == GENERATIONS for g in at.values()) and _audited(out) < len(RUNS), (at, _audited(out))
    kill("audit-job:2")  # mid-audit: the second simulation of the first audit the resume owes
    assert _audited(out) < len(RUNS)  # premise: an audit was still owed at this kill
    if backend == "hybrid":
        # The last resume on a machine that would calibrate another split (every body on C),
        # with the calibration cache gone: it must use the split stored with its runs.
        from mjxevo.sim import calibrate

        (out / calibrate.CALIBRATION_FILE).unlink()
        monkeypatch.setattr(calibrate, "measure", lambda *a, **k: OTHER_FIGURES)
    assert study.main([str(toml), "--out", str(out), "--resume", "--quiet"]) == 0
    return out, copies


def _patch(backend: str, monkeypatch) -> None:
    """In this process, what `_preamble` does in the killed ones."""
    if backend == "mujoco":
        return
    from mjxevo.sim import calibrate
    from mjxevo.sim.templates.template_host import TemplateHost

    monkeypatch.setattr(TemplateHost, "lookahead_adds", property(lambda self: 0, lambda self, value: None), raising=False)
    monkeypatch.setattr(calibrate, "measure", lambda *a, **k: FIGURES)


@pytest.mark.parametrize("backend", ["mujoco", "warp", "hybrid"])
def test_a_study_killed_at_every_point_resumes_to_the_uninterrupted_one(backend, tmp_path, monkeypatch):
    """Catches (each mutant run, each fails here): a resume that computes a committed
    generation again (today's resume from an older checkpoint: a kill between a commit and its
    checkpoint rewrote that generation's rows); a finished run's audit not paid by the resume
    (a kill between the last commit and the audit left the audit tables empty); runs of one
    template resumed each at its own generation instead of in the study's phase, and a
    template that does not grow as it grew (its growth log differs; Warp's rows may differ in
    the last digits); a
    resumed hybrid study that calibrates again instead of reading its stored split back."""
    if backend != "mujoco":
        pytest.importorskip("warp")
    _patch(backend, monkeypatch)
    toml = tmp_path / "kills.toml"
    toml.write_text(STUDY.replace("BACKEND", backend))
    whole = tmp_path / "whole"
    assert study.main([str(toml), "--out", str(whole), "--quiet"]) == 0
    if backend == "hybrid":  # premise: the calibrated split puts bodies on both sides
        assert {r[0] for n in RUNS for r in sqlite3.connect(whole / n / "run.sqlite").execute("SELECT backend FROM individuals")} == {"warp", "mujoco"}
    out, copies = _chain(backend, tmp_path, monkeypatch)
    if backend != "mujoco":  # the template grew as it grew uninterrupted: the same growths, at the same steps
        from mjxevo.run import growths

        logged = [growths.read([d / n / "checkpoint" for n in RUNS]) for d in (out, whole)]
        assert logged[0] == logged[1] and len(logged[1]) >= (2 if backend == "warp" else 1), logged  # premise (warp): it grew after the first step too
    for name in RUNS:
        got = _rows(out / name / "run.sqlite", timing=False)
        want = _rows(whole / name / "run.sqlite", timing=False)
        assert got.keys() == want.keys()
        for table in want:
            assert got[table] == want[table], (backend, name, table)
        assert len(got["generations"]) == GENERATIONS + 1 and len(got["audit_runs"]) == 1 and len(got["audit"]) == 4
        after = _rows(out / name / "run.sqlite", timing=True)
        for k, copy in enumerate(copies):
            if not (copy / name / "run.sqlite").exists():
                continue
            for table, rows in _rows(copy / name / "run.sqlite", timing=True).items():
                lost = set(rows) - set(after[table])
                assert not lost, (backend, f"kill {k}", name, table, sorted(lost)[:3])
