"""The claims table (issue 36): the paper's claims judged under the run's physics and under
reference, from each run's stored re-score, on a tiny study with the claims' budgets."""

import shutil
import sqlite3
from pathlib import Path

import pytest
from scipy import stats

from mjxevo import report, study

ROOT = Path(__file__).resolve().parents[2]
CLAIMS_STUDY = ROOT / "tests" / "study" / "claims.toml"
EVALUATIONS = 2  # what a B=1 run of claims.toml has: 2 bodies x 1; the B=30 runs have it from their generation 0


@pytest.fixture(scope="module")
def claims_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("claims") / "study"
    study.run_study(CLAIMS_STUDY, out, quiet=True)
    return out


def _runs(out: Path, env: str, budget: int) -> list[Path]:
    return sorted(out.glob(f"{env}-b{budget}/*/run.sqlite"))


def _means(db: Path, column: str) -> float:
    """Generation 0's population mean: of the stored fitness (the run's physics) or of the stored re-score."""
    with sqlite3.connect(db) as c:
        if column == "run":
            return c.execute("SELECT mean_fitness FROM generations WHERE generation = 0").fetchone()[0]
        return c.execute("SELECT AVG(reference) FROM rescore WHERE generation = 0").fetchone()[0]


def _row(res: dict, env: str, budget_b: int) -> dict:
    return next(c for c in res["claims"] if c["env"] == env and c["budget_b"] == budget_b)


def test_claims_table_has_both_physics_from_the_stored_reference_scores(claims_study):
    """Every SPEC 7 claim has a row; those with both budgets carry the Mann-Whitney p of the
    runs' own population means and of their re-scored means, read from the databases here;
    a claim without its budget, or whose n cannot reach its level, says why; the report
    computed nothing (every reference value is the runs' own stored re-score) and draws
    figure 3 under both physics.

    Catches: the reference column computed from anything but the stored re-score (another
    generation, the run's own fitness, the elites only); a claim row missing or judged without
    its budgets; a level that n cannot reach reported as a verdict; figure 3 drawn once."""
    res, _ = report.compute(claims_study, target=EVALUATIONS, audit="off")
    assert [(c["env"], c["budget_a"], c["budget_b"], c["level"]) for c in res["claims"]] == [
        ("hills", 1, 50, 0.05), ("hills", 1, 30, 0.01), ("flat", 1, 50, 0.05), ("flat", 1, 30, 0.05)]
    ref = res["fitness_at_evaluations_reference"]
    assert {v["source"] for d in ref["values"].values() for vals in d.values() for v in vals} == {"stored by the run"}
    assert ref["missing"] == [] and ref["computed_cpu_s"] == 0
    for env in ("flat", "hills"):
        row = _row(res, env, 30)
        for side in ("run", "reference"):
            a = [_means(db, side) for db in _runs(claims_study, env, 1)]
            b = [_means(db, side) for db in _runs(claims_study, env, 30)]
            assert len(a) == len(b) == 4
            assert row[side]["p"] == pytest.approx(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue, rel=1e-12)
            assert row[side]["median_b"] == pytest.approx(float(sorted(b)[1] + sorted(b)[2]) / 2, rel=1e-12)
            assert row[side]["smallest_p"] == pytest.approx(2 / 70)  # 4 vs 4: 2 / C(8, 4)
        assert row["run"]["p"] != row["reference"]["p"] or row["run"]["median_a"] != row["reference"]["median_a"]
        no_b50 = _row(res, env, 50)
        assert no_b50["run"]["holds"] is None and no_b50["run"]["why"] == f"no runs of B=50 on {env}"
        assert no_b50["reference"]["why"] == f"no runs of B=50 on {env}"
    hills = _row(res, "hills", 30)  # p < 0.01 is out of reach of 4 vs 4 (smallest 0.029)
    assert hills["run"]["holds"] is None and "4 vs 4 runs cannot reach p < 0.01" in hills["run"]["why"]
    assert _row(res, "flat", 30)["run"]["holds"] in (True, False) and _row(res, "flat", 30)["reference"]["holds"] in (True, False)
    md = report.markdown(res)
    top = md.split("## Experiments")[0]
    assert "## The paper's claims (SPEC 7)" in top and sum(line.startswith(("| hills:", "| flat:")) for line in top.splitlines()) == 4
    assert "Judged at 2 evaluations (--evaluations), not the paper's 100,000" in top
    fig = report.boxes_figure(res["fitness_at_evaluations"], ref)
    assert sorted(ax.get_title() for ax in fig.axes) == ["flat, reference (MuJoCo C, 1 ms RK4)", "flat, run's physics",
                                                        "hills, reference (MuJoCo C, 1 ms RK4)", "hills, run's physics"]


def _set_reference(db: Path, value: float) -> None:
    with sqlite3.connect(db) as c:
        c.execute("UPDATE rescore SET reference = ? WHERE generation = 0", (value,))


def test_changed_reference_scores_change_the_verdict(claims_study, tmp_path):
    """The stored re-scores of flat's runs set by hand: B=30's interleaved with B=1's (ranks
    1 < 1.5 < 2 < ...: p = 0.69), "little difference" holds under reference; B=30's all above
    B=1's (p = 2/70 = 0.029 < 0.05), it does not.  The run-physics column stays as it was.

    Catches: a reference column that reads the runs' own fitness (checked: it fails, the
    verdict never moves), or the audit's elites instead of the whole population's re-score;
    a verdict that ignores p."""
    out = tmp_path / "study"
    shutil.copytree(claims_study, out)
    b1, b30 = _runs(out, "flat", 1), _runs(out, "flat", 30)
    for k, db in enumerate(b1):
        _set_reference(db, 1.0 + k)
    verdicts = {}
    for name, offset in (("interleaved", 0.5), ("above", 10.0)):
        for k, db in enumerate(b30):
            _set_reference(db, 1.0 + k + offset)
        res, _ = report.compute(out, target=EVALUATIONS, audit="off")
        verdicts[name] = _row(res, "flat", 30)
    assert verdicts["interleaved"]["reference"]["p"] == pytest.approx(stats.mannwhitneyu([1, 2, 3, 4], [1.5, 2.5, 3.5, 4.5]).pvalue)
    assert verdicts["interleaved"]["reference"]["holds"] is True
    assert verdicts["above"]["reference"]["p"] == pytest.approx(2 / 70) and verdicts["above"]["reference"]["holds"] is False
    assert verdicts["interleaved"]["run"] == verdicts["above"]["run"]
    run_holds = verdicts["above"]["run"]["holds"]
    assert {verdicts[k]["agree"] for k in verdicts} == {run_holds is True, run_holds is False}
