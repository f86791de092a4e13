"""Whole populations re-scored under reference at the end of a run (mjxevo.rescore, issue 36)."""

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

from mjxevo import rescore
from mjxevo.run import main

ROOT = Path(__file__).resolve().parents[2]
# Population 6: six reference simulations per re-scored generation; 0.2-s evaluations keep them cheap.
SMALL = ["--env", "flat", "--budget", "1", "--generations", "1", "--population", "6", "--offspring", "2", "--duration", "0.2",
         "--backend", "mujoco", "--workers", "1"]
KILL_AFTER = 4  # the hook kills when the 4th simulation has finished, before it is stored: 3 rows stored


def _paper_evaluations(population: int, offspring: int, budget: int, generations: int) -> list[tuple[int, int]]:
    """paper.toml's cumulative evaluations per generation: (population + offspring x g) x B."""
    return [(g, (population + offspring * g) * budget) for g in range(generations + 1)]


def test_claims_generation_is_the_first_with_100000_evaluations():
    """paper.toml's runs (population 50, offspring 10): B=30 reaches 100,000 evaluations at
    generation 329 (100,200), B=50 exactly at 195 (100,000), B=1 at its last, 9995 (SPEC 7;
    experiments/paper-claims.toml states the same generations).  A run short of the count
    re-scores its last generation only.

    Catches: a strict '>' (B=50 would take 196), the last generation instead of the first that
    reaches the count, the claims generation dropped where it is the last."""
    assert rescore.CLAIMS_EVALUATIONS == 100_000
    assert rescore.targets(_paper_evaluations(50, 10, 30, 495)) == {329: "claims", 495: "last"}
    assert rescore.targets(_paper_evaluations(50, 10, 50, 495)) == {195: "claims", 495: "last"}
    assert rescore.targets(_paper_evaluations(50, 10, 1, 9995)) == {9995: "claims+last"}
    assert rescore.targets(_paper_evaluations(6, 4, 5, 3)) == {3: "last"}
    assert rescore.targets([]) == {}


def _rows(db: Path) -> list[tuple]:
    with sqlite3.connect(db) as c:
        return c.execute("SELECT generation, individual_id, position, stored, reference, reference_cpu_s FROM rescore "
                         "ORDER BY generation, position").fetchall()


def test_a_rescore_killed_mid_way_resumes_with_the_missing_rows_only(tmp_path, capsys):
    """A run killed (SIGKILL, by the test hook, as its 4th simulation finishes) during its re-score,
    then resumed: the resume simulates the 3 members left, keeps the 3 stored rows as they
    were, and the 6 rows equal those of the same run uninterrupted.  Each row is the member's
    stored fitness, its population position, and under reference the value the audit's
    reference check gives the same body (the same model).

    Catches (each checked to fail, then reverted): every member simulated again on resume
    (`missing` returning all: "6 members"); rows written only at the end of a generation's
    re-score (the kill finds no row); a resume that does not re-score a finished run
    (3 rows); the run's own physics simulated instead of reference (differs from the audit's
    reference); positions or stored fitness from the wrong member."""
    whole = tmp_path / "whole"
    assert main([*SMALL, "--quiet", "--out", str(whole)]) == 0
    expected = _rows(whole / "c1-s0" / "run.sqlite")
    assert len(expected) == 6 and {r[0] for r in expected} == {1}
    with sqlite3.connect(whole / "c1-s0" / "run.sqlite") as c:
        population = c.execute("SELECT p.position, i.id, i.fitness FROM population p JOIN individuals i ON i.id = p.individual_id "
                               "WHERE p.generation = 1 ORDER BY p.position").fetchall()
        audited = dict(c.execute("SELECT individual_id, reference FROM audit WHERE generation = 1").fetchall())
        (purpose, members) = c.execute("SELECT purpose, members FROM rescore_runs WHERE generation = 1").fetchone()
    assert (purpose, members) == ("last", 6)
    assert [(r[2], r[1], r[3]) for r in expected] == population
    assert {r[1]: r[4] for r in expected} == audited  # the audit's top 6 of 6: the same reference simulation
    assert any(abs(r[4] - r[3]) > 1e-6 for r in expected)  # and reference is not the run's own physics

    killed = tmp_path / "killed"
    env = dict(os.environ, **{rescore.KILL_AFTER_ROWS_ENV: str(KILL_AFTER)})
    p = subprocess.run([sys.executable, "-m", "mjxevo.run", *SMALL, "--quiet", "--out", str(killed)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == -9, p.stderr[-2000:]
    before = _rows(killed / "c1-s0" / "run.sqlite")
    assert len(before) == KILL_AFTER - 1
    capsys.readouterr()
    assert main(["--resume", "--out", str(killed), "--workers", "1"]) == 0
    assert "[rescore] killed/c1-s0: 3 members to simulate under reference" in capsys.readouterr().err
    after = _rows(killed / "c1-s0" / "run.sqlite")
    assert [r for r in after if r[1] in {b[1] for b in before}] == before  # kept, CPU seconds included: not simulated again
    assert [r[:5] for r in after] == [r[:5] for r in expected]


def test_rows_are_stored_in_the_order_submitted_whatever_order_the_pool_finishes():
    """The pool's workers finish a re-score's simulations in any order; its rows are stored in
    the order they were submitted (each as soon as every one before it is done), so two runs of a
    study hold the same table row for row.  Catches rows stored as they finish (on a 16-core
    machine two runs' `rescore` tables then differed in row order)."""
    from mjxevo.rescore import Rescorer

    class Handle:
        def __init__(self, value):
            self.value, self.done = value, False

        def ready(self):
            return self.done

        def get(self):
            return self.value

    handles = [Handle(k) for k in range(4)]
    rescorer = Rescorer()
    stored = []
    rescorer._store = lambda state, generation, member, result: stored.append(result)
    rescorer.pending = [{"state": None, "generation": 0, "member": None, "handle": h} for h in handles]
    handles[2].done = handles[1].done = True  # finished out of order, the first still running
    rescorer.poll()
    assert stored == []
    handles[0].done = True
    rescorer.poll()
    assert stored == [0, 1, 2] and len(rescorer.pending) == 1
    rescorer.poll(wait=True)
    assert stored == [0, 1, 2, 3] and rescorer.pending == []
