"""The physics audit at the end of a run (mjxevo.audit, issue 21), on known cases."""

import json
import shutil
import sqlite3
from pathlib import Path

import pytest

from mjxevo import audit
from mjxevo import config as C
from mjxevo.run import RunConfig, run_group

ROOT = Path(__file__).resolve().parents[2]
# A ridge's slope under the spawn (first crest 0.3 m ahead, half-base 0.4 m), so that the terrain
# matters from the first tick; 0.3-s evaluations keep the reference cheap.
HILLS = C.TerrainConfig("hills", first_ridge=0.3)


def _run(tmp_path: Path, physics: str) -> Path:
    cfg = RunConfig(seed=3, backend="mujoco", physics=physics, generations=1, terrain=HILLS,
                    control=C.ControlConfig(duration=0.3), learn=C.LearnConfig(budget=2),
                    evolve=C.EvolveConfig(population=4, offspring=2, generations=1))
    run_group([cfg], tmp_path / physics, resume=False, workers=1, quiet=True)
    return tmp_path / physics / cfg.name / "run.sqlite"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("audit")
    return {p: _run(base, p) for p in ("reference", "euler")}


def _stored(db: Path) -> dict:
    con = sqlite3.connect(db)
    try:
        return audit.load(con)
    finally:
        con.close()


def test_a_run_under_the_reference_audits_to_full_agreement(runs):
    """A run evolved under `reference` itself: its elites re-simulated under `reference` give
    their stored fitness, so rank agreement 1 and 100 % kept, and nothing is flagged.

    Catches (each checked to fail, then reverted): the reference models built on another
    terrain than the run's (the default hills, first crest 1.1 m: kept 99.98 %, rank 0.8) or
    without the run's spawn clearance; results handed back to the wrong elites (the pool's
    output read in another order than the jobs: Spearman 0.4); the audit not run, or not
    stored, at the end of run_group (no audit)."""
    a = _stored(runs["reference"])
    assert a is not None and a["generation"] == 1
    assert len(a["rows"]) == 4 and [r["rank"] for r in a["rows"]] == list(range(4))
    m = audit.metrics(a["rows"])
    assert m["rho_reference"] == pytest.approx(1.0, abs=1e-12)
    # the stored fitness passes through the learner's float32: equal to ~1e-7
    assert m["kept_reference_mean"] == pytest.approx(1.0, abs=1e-6) and m["kept_reference_median"] == pytest.approx(1.0, abs=1e-6)
    assert m["not_reproduced"] == [] and m["max_replay_difference"] < 1e-6
    assert m["reference_cpu_s"] > 0 and a["settings"]["own_physics"]["name"] == "reference"
    # the elites are the final population's fittest, by stored fitness
    con = sqlite3.connect(runs["reference"])
    top = con.execute("SELECT i.id FROM population p JOIN individuals i ON i.id = p.individual_id WHERE p.generation = 1 "
                      "ORDER BY i.fitness DESC").fetchall()
    con.close()
    assert [r["individual_id"] for r in a["rows"]] == [t[0] for t in top]


def test_a_stored_fitness_that_does_not_reproduce_is_flagged(runs, tmp_path):
    """An euler run whose stored fitness of one elite is changed by 5 cm: the audit (as the
    report computes it for a database without a stored audit) flags that elite and no other.

    Catches (each checked to fail, then reverted): a flag taken from the reference's re-score
    instead of the exact replay (flags every elite the reference moves); no flag at all;
    replays matched to the wrong elites (flags others).  (A flag from the 1e-6 m perturbed
    re-score is not caught: over 0.3 s the perturbation moves no elite by 1 mm.)"""
    db = tmp_path / "run.sqlite"
    shutil.copyfile(runs["euler"], db)
    con = sqlite3.connect(db)
    victim = con.execute("SELECT individual_id FROM audit WHERE rank = 2").fetchone()[0]
    con.execute("UPDATE individuals SET fitness = fitness + 0.05 WHERE id = ?", (victim,))
    con.execute("DELETE FROM audit")
    con.execute("DELETE FROM audit_runs")
    con.commit()
    config = json.loads(con.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0])
    (result,) = audit.run_audits([(config, con)], workers=1)
    con.close()
    m = audit.metrics(result.rows())
    assert m["not_reproduced"] == [victim]
    # the untouched run: nothing flagged, yet the reference does move its elites (not a trivial pass)
    plain = audit.metrics(_stored(runs["euler"])["rows"])
    assert plain["not_reproduced"] == [] and plain["max_replay_difference"] < 1e-6
    assert plain["kept_reference_mean"] != pytest.approx(1.0, abs=1e-4)


def test_audit_flag_off_stored_and_checked(tmp_path, capsys):
    """--audit off: no audit, stored in the run's config; a resume may turn it on (it decides
    no result), which audits the finished run; a bad value is a one-line error naming the flag
    and the allowed values, exit 2, for run and study (flag or file) and for the report.

    Catches: the flag ignored (an audit written anyway), not stored in the config, refused on
    resume as a config difference, a finished run never audited on resume, a bad value
    accepted or reported as a traceback."""
    from mjxevo import report, run, study

    small = ["--env", "flat", "--budget", "1", "--generations", "1", "--population", "3", "--offspring", "2", "--duration", "0.2",
             "--backend", "mujoco", "--workers", "1", "--quiet", "--out", str(tmp_path / "r")]
    assert run.main([*small, "--audit", "off"]) == 0
    db = tmp_path / "r" / "c1-s0" / "run.sqlite"
    con = sqlite3.connect(db)
    assert json.loads(con.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0])["audit"] == "off"
    assert con.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == 0
    con.close()
    assert run.main(["--resume", "--out", str(tmp_path / "r"), "--audit", "on", "--workers", "1", "--quiet"]) == 0
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM audit WHERE generation = 1").fetchone()[0] == 3
    con.close()
    toml = tmp_path / "c.toml"
    toml.write_text('audit = "no"\n')
    capsys.readouterr()
    for main, argv, message in (
            (run.main, [*small[:-1], str(tmp_path / "bad"), "--audit", "maybe"], "--audit 'maybe': allowed on, off"),
            (study.main, [str(ROOT / "tests" / "study" / "tiny.toml"), "--out", str(tmp_path / "s"), "--audit", "maybe"], "--audit 'maybe': allowed on, off"),
            (run.main, ["--config", str(toml), "--out", str(tmp_path / "bad2")], "audit = 'no': allowed on, off"),
            (report.main, [str(tmp_path / "r"), "--out", str(tmp_path / "rep"), "--audit", "yes"], "--audit 'yes': allowed on, all, off")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "bad").exists() and not (tmp_path / "s").exists() and not (tmp_path / "rep").exists()
