"""experiments/smoke.toml end to end: study -> report -> export, checked against sqlite3 directly."""

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mjxevo import export, report, study

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "experiments" / "smoke.toml"


def _study(*args, check=True, timeout=900):
    p = subprocess.run([sys.executable, "-m", "mjxevo.study", *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if check:
        assert p.returncode == 0, p.stderr[-3000:]
    return p


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "study"
    p = _study(SMOKE, "--out", out, "--quiet")
    return out, p


def _sql_last_mean(db: Path) -> tuple[int, int, float]:
    with sqlite3.connect(db) as c:
        g, ev = c.execute("SELECT generation, evaluations FROM generations ORDER BY generation DESC LIMIT 1").fetchone()
        (mean,) = c.execute(
            "SELECT AVG(i.fitness) FROM population p JOIN individuals i ON i.id = p.individual_id WHERE p.generation = ?", (g,)
        ).fetchone()
    return g, ev, mean


def _sql_means(db: Path) -> list[tuple[int, int, float]]:
    with sqlite3.connect(db) as c:
        return c.execute(
            "SELECT p.generation, g.evaluations, AVG(i.fitness) FROM population p JOIN individuals i ON i.id = p.individual_id "
            "JOIN generations g ON g.generation = p.generation GROUP BY p.generation ORDER BY p.generation"
        ).fetchall()


def test_smoke_study_runs_every_run(smoke):
    out, p = smoke
    dbs = sorted(out.glob("*/*/run.sqlite"))
    assert len(dbs) == 16
    assert sorted({d.parent.parent.name for d in dbs}) == ["flat-b1", "flat-b5", "hills-b1", "hills-b5"]
    for db in dbs:
        g, ev, _ = _sql_last_mean(db)
        budget = int(db.parent.parent.name.split("-b")[1])
        assert g == 3 and ev == budget * (6 + 3 * 4)
    assert (out / "study.toml").read_text() == SMOKE.read_text()
    assert (out / "flat-b1" / "group.toml").exists()
    assert "one stream: 16 runs of 4 groups" in p.stderr


def test_rerun_skips_finished_runs(smoke):
    out, _ = smoke
    before = {d: d.stat().st_mtime_ns for d in out.glob("*/*/run.sqlite")}
    p = _study(SMOKE, "--out", out, "--quiet")
    assert p.stderr.count("skipped") == 4
    assert before == {d: d.stat().st_mtime_ns for d in out.glob("*/*/run.sqlite")}
    d = _study(SMOKE, "--out", out, "--dry-run")
    assert "16 runs: 16 done, 0 partial, 0 new" in d.stdout


def test_report_matches_independent_sql(smoke, tmp_path):
    out, _ = smoke
    assert report.main([str(out), "--out", str(tmp_path)]) == 0
    for f in ("report.md", "report.json", "fitness_curves.png", "fitness_curves_by_controllers.png", "boxplot_evaluations.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    res = json.loads((tmp_path / "report.json").read_text())
    assert res["missing_runs"] == [] and res["incomplete_runs"] == [] and res["n_runs_found"] == 16
    # The report states the physics every run had (one preset, self-collision on: SPEC 1).
    assert len(res["physics"]) == 1 and res["physics"][0]["runs"] == 16 and res["physics"][0]["self_collision"] is True
    md = (tmp_path / "report.md").read_text()
    assert f"Physics: preset `{res['physics'][0]['preset']}` (" in md and "robot self-collision on; 16 runs" in md
    # 1. each run's last-generation mean population fitness, recomputed in SQL
    for r in res["runs"]:
        g, ev, mean = _sql_last_mean(out / r["run"] / "run.sqlite")
        assert r["final"]["generation"] == g and r["final"]["evaluations"] == ev
        assert r["final"]["mean_fitness"] == pytest.approx(mean, abs=1e-12)
    # 2. the curves: mean and std over the runs of a budget, per generation
    for env in ("flat", "hills"):
        for b in (1, 5):
            per_run = [_sql_means(db) for db in sorted(out.glob(f"{env}-b{b}/*/run.sqlite"))]
            vals = np.array([[m for _, _, m in rows] for rows in per_run])
            c = res["curves_by_budget"][env][str(b)]
            np.testing.assert_allclose(c["mean"], vals.mean(0), atol=1e-12)
            np.testing.assert_allclose(c["std"], vals.std(0, ddof=1), atol=1e-12)
            assert c["evaluations"] == [float(ev) for _, ev, _ in per_run[0]]
    # 3. box-plot values and rank tests: smallest final evaluation count is 18 (B=1)
    at = res["fitness_at_evaluations"]
    assert at["effective"] == 18 and "fewer than 100,000" in at["note"]
    for env in ("flat", "hills"):
        xs = {}
        for b in (1, 5):
            xs[b] = []
            for db in sorted(out.glob(f"{env}-b{b}/*/run.sqlite")):
                rows = _sql_means(db)
                xs[b].append(next(m for _, ev, m in rows if ev >= 18))
            assert sorted(v["mean_fitness"] for v in at["values"][env][str(b)]) == pytest.approx(sorted(xs[b]), abs=1e-12)
        t = next(t for t in res["rank_tests"] if t["env"] == env)
        assert (t["budget_a"], t["budget_b"]) == (1, 5)
        assert t["mannwhitney_p"] == pytest.approx(stats.mannwhitneyu(xs[1], xs[5]).pvalue)
        assert t["ranksums_p"] == pytest.approx(stats.ranksums(xs[1], xs[5]).pvalue)
    # 4. best body per experiment = max fitness over the experiment's individuals
    assert len(res["best_per_experiment"]) == 8
    for b in res["best_per_experiment"]:
        best = -np.inf
        for db in out.glob(f"{b['env']}-b{b['budget']}/c{b['controllers']}-s*/run.sqlite"):
            with sqlite3.connect(db) as c:
                best = max(best, c.execute("SELECT MAX(fitness) FROM individuals").fetchone()[0])
        assert b["fitness"] == pytest.approx(best, abs=1e-12)
        with sqlite3.connect(out / b["run"] / "run.sqlite") as c:
            assert c.execute("SELECT fitness, generation FROM individuals WHERE id = ?", (b["individual_id"],)).fetchone() == (
                pytest.approx(b["fitness"]), b["generation"])
    md = (tmp_path / "report.md").read_text()
    assert "Every run is complete" in md and "Mann-Whitney" in md and "![box plots](boxplot_evaluations.png)" in md


def test_report_on_partial_study(smoke, tmp_path):
    import shutil

    out, _ = smoke
    part = tmp_path / "partial"
    shutil.copytree(out, part)
    shutil.rmtree(part / "hills-b5" / "c4-s1")
    with sqlite3.connect(part / "flat-b1" / "c1-s0" / "run.sqlite") as c:  # as if killed after generation 1
        for t in ("population", "generations", "timing", "individuals"):
            c.execute(f"DELETE FROM {t} WHERE generation > 1")
    res = report.write_report(part, tmp_path / "rep")
    assert res["missing_runs"] == ["hills-b5/c4-s1"]
    assert res["incomplete_runs"] == [{"run": "flat-b1/c1-s0", "generations_done": 2, "generations_expected": 4}]
    assert res["n_runs_found"] == 15
    assert res["curves_by_budget"]["flat"]["1"]["n"] == [4, 4, 3, 3]
    assert res["fitness_at_evaluations"]["effective"] == 10  # the truncated run has 6 + 4 evaluations
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Missing runs (1)" in md and "hills-b5/c4-s1" in md and "flat-b1/c1-s0 (2/4 generations)" in md
    # The physics audit of a partial study: the truncated run's current population (generation
    # 1) has no stored audit (its run's is of generation 3): an unfinished run is audited at its
    # end, or by `--audit all`.  A finished run whose database predates the audit tables is
    # audited by the report, and gets what the run stored at its end.
    assert {e["run"]: e for e in res["audit"]["runs"]}["flat-b1/c1-s0"]["source"].startswith("not yet (unfinished")
    with sqlite3.connect(part / "hills-b1" / "c1-s0" / "run.sqlite") as c:
        c.execute("DROP TABLE audit")
        c.execute("DROP TABLE audit_runs")
    res, _ = report.compute(part, audit="all", audit_cache=tmp_path / "audit-cache.json")
    by_run = {e["run"]: e for e in res["audit"]["runs"]}
    assert by_run["flat-b1/c1-s0"]["source"] == by_run["hills-b1/c1-s0"]["source"] == "computed by this report"
    assert by_run["flat-b1/c1-s0"]["generation"] == 1 and len(by_run["flat-b1/c1-s0"]["rows"]) == 6
    assert sum(e["source"] == "stored at the end of the run" for e in by_run.values()) == 13
    with sqlite3.connect(out / "hills-b1" / "c1-s0" / "run.sqlite") as c:
        stored = c.execute("SELECT individual_id, stored, replay, own_perturbed, reference FROM audit ORDER BY rank").fetchall()
    assert [tuple(r[k] for k in ("individual_id", "stored", "replay", "own_perturbed", "reference"))
            for r in by_run["hills-b1/c1-s0"]["rows"]] == stored
    again, _ = report.compute(part, audit="all", audit_cache=tmp_path / "audit-cache.json")  # the report's audits are cached
    assert {e["source"] for e in again["audit"]["runs"]} == {"stored at the end of the run", "computed by a report (cached)"}
    drop = lambda xs: [{k: v for k, v in x.items() if k != "sources"} for x in xs]  # noqa: E731
    assert drop(again["audit"]["experiments"]) == drop(res["audit"]["experiments"])
    d = _study(part / "study.toml", "--out", part, "--dry-run")
    # hills-b1/c1-s0 has every generation but no stored audit (its tables dropped above): it still
    # owes its audit, which a resume pays, so it is not done (issue 35).
    assert "13 done, 2 partial, 1 new" in d.stdout and "c1-s0(partial)" in d.stdout.split("hills-b1:")[1].splitlines()[0]


def test_report_shows_the_physics_audit(smoke, tmp_path):
    """Every run of the smoke study audited its physics at its end (the stream's hook), and the
    report shows per experiment what the elites keep under `reference`, their Spearman and the
    reference's CPU s, from the stored audits: checked against the audit table read directly.

    Catches: no audit at the end of a run in a stream (no rows); the report ignoring the stored
    audits (it would simulate them again: source and cost differ) or showing no table; kept or
    Spearman computed from anything but the stored rows, or averaged over the wrong runs."""
    out, _ = smoke
    res, _ = report.compute(out)
    a = res["audit"]
    assert {e["source"] for e in a["runs"]} == {"stored at the end of the run"} and a["computed_cpu_s"] == 0
    assert len(a["experiments"]) == 8
    for x in a["experiments"]:
        assert x["runs"] == x["audited"] == 2 and x["elites"] == 12 and x["own_presets"] == ["euler"]
        kept, rho, cpu = [], [], 0.0
        for db in sorted(out.glob(f"{x['env']}-b{x['budget']}/c{x['controllers']}-s*/run.sqlite")):
            with sqlite3.connect(db) as c:
                (g,) = c.execute("SELECT MAX(generation) FROM generations").fetchone()
                rows = np.array(c.execute("SELECT stored, reference, reference_cpu_s FROM audit WHERE generation = ?", (g,)).fetchall())
            assert len(rows) == 6
            kept.append(rows[:, 1].mean() / rows[:, 0].mean())
            rho.append(stats.spearmanr(rows[:, 0], rows[:, 1]).statistic)
            cpu += rows[:, 2].sum()
        assert x["kept_reference_mean"] == pytest.approx(np.mean(kept), rel=1e-9)
        assert x["rho_reference"] == pytest.approx(np.nanmean(rho), rel=1e-9)
        assert x["reference_cpu_s"] == pytest.approx(cpu, rel=1e-9) and cpu > 0
        assert x["not_reproduced"] == []
    # The re-score (issue 36), on the stream's MuJoCo C pool: every run's last population, each
    # member once, its elites' reference equal to their audit's (the same simulation); the B=5
    # runs' figure 3 generation (0: 30 evaluations >= the B=1 runs' 18) was re-scored by the report.
    for db in sorted(out.glob("*/*/run.sqlite")):
        with sqlite3.connect(db) as c:
            assert c.execute("SELECT generation, purpose, members FROM rescore_runs").fetchall() == [(3, "last", 6)]
            rows = dict(c.execute("SELECT individual_id, reference FROM rescore WHERE generation = 3").fetchall())
            audited = dict(c.execute("SELECT individual_id, reference FROM audit WHERE generation = 3").fetchall())
        assert len(rows) == 6 and rows == audited
    sources = {v["source"] for d in res["fitness_at_evaluations_reference"]["values"].values() for vals in d.values() for v in vals}
    assert sources == {"stored by the run", "re-scored by this report"}
    section = report.markdown(res).split("## Physics audit")[1]
    assert "kept under reference (mean / median)" in section and "Spearman (stored, reference)" in section
    assert sum(line.startswith(("| flat |", "| hills |")) for line in section.splitlines()) == 8


def test_export_csv(smoke, tmp_path):
    out, _ = smoke
    assert export.main([str(out), "--out", str(tmp_path / "s.csv"), "--individuals", str(tmp_path / "i.csv")]) == 0
    import csv

    rows = list(csv.DictReader(open(tmp_path / "s.csv")))
    assert len(rows) == 16 * 4
    r = next(r for r in rows if r["run"] == "hills-b5/c4-s1" and r["generation"] == "3")
    assert (r["env"], r["budget"], r["controllers"], r["seed"], r["evaluations"]) == ("hills", "5", "4", "1", "90")
    # the study's duration and EA sizes (experiments/smoke.toml: 2 s, 6, 4) are columns too
    assert (float(r["duration"]), r["population"], r["offspring"]) == (2.0, "6", "4")
    _, _, mean = _sql_last_mean(out / "hills-b5" / "c4-s1" / "run.sqlite")
    assert float(r["mean_fitness"]) == pytest.approx(mean, abs=1e-12)
    inds = list(csv.DictReader(open(tmp_path / "i.csv")))
    assert len(inds) == 16 * 18


def test_export_parquet(smoke, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out, _ = smoke
    assert export.main([str(out), "--out", str(tmp_path / "s.parquet"), "--parquet"]) == 0
    t = pq.read_table(tmp_path / "s.parquet")
    assert t.num_rows == 64 and t.column("budget").to_pylist()[0] in (1, 5)


def _gen0_fitness(db: Path) -> list[float]:
    with sqlite3.connect(db) as c:
        return [f for (f,) in c.execute("SELECT fitness FROM individuals WHERE generation = 0 ORDER BY id")]


def test_flat_and_hills_give_different_results(smoke, tmp_path):
    """Catches: a smoke study whose hills never come within reach of its 2-s evaluations
    (first ridge at the paper's 1.1 m): flat and hills then gave identical numbers.  The
    initial population is the same on both terrains (it depends on the seed only), so any
    difference comes from the ground."""
    out, _ = smoke
    for flat in sorted(out.glob("flat-b*/*/run.sqlite")):
        hills = out / flat.relative_to(out).as_posix().replace("flat-", "hills-", 1)
        a, b = _gen0_fitness(flat), _gen0_fitness(hills)
        assert len(a) == len(b) == 6
        assert all(x != y for x, y in zip(a, b)), (flat, a, b)  # every body reaches a slope
    res = report.write_report(out, tmp_path)
    vals = res["fitness_at_evaluations"]["values"]
    assert [v["mean_fitness"] for v in vals["flat"]["1"]] != [v["mean_fitness"] for v in vals["hills"]["1"]]


def test_report_states_terrain_physics_and_duration(smoke, tmp_path):
    """Catches: a report.md that does not say on what ground, with which physics preset and
    how long each experiment's bodies were evaluated."""
    out, _ = smoke
    report.write_report(out, tmp_path)
    section = (tmp_path / "report.md").read_text().split("## Experiments", 1)[1].split("\n## ", 1)[0]
    assert "| terrain | B | C | ground | physics preset | evaluation (s) |" in section
    assert len([line for line in section.splitlines() if line.startswith("| flat |") or line.startswith("| hills |")]) == 8
    rows = [line for line in section.splitlines() if line.startswith("| hills | 5 | 4 |") or line.startswith("| flat | 1 | 1 |")]
    assert len(rows) == 2, section
    hills = next(r for r in rows if r.startswith("| hills"))
    # smoke.toml: first crest 0.45 m, default hills 0.35 m high every 2 m; the default physics "euler"; 2 s
    assert "hills 0.35 m high every 2 m" in hills and "first crest 0.45 m" in hills and "| euler | 2 |" in hills
    assert "| flat | euler | 2 |" in next(r for r in rows if r.startswith("| flat"))


def test_study_ends_with_a_summary(smoke):
    """Catches: a study that ends without an overall summary (per group: runs, generations,
    best and mean final fitness) or with numbers that are not the databases'."""
    out, p = smoke
    lines = p.stderr.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("[study] summary of"))
    for group in ("flat-b1", "flat-b5", "hills-b1", "hills-b5"):
        row = next(line.split() for line in lines[start:] if line.split()[:1] == [group])
        finals = [sqlite3.connect(db).execute(
            "SELECT best_fitness, mean_fitness FROM generations ORDER BY generation DESC LIMIT 1").fetchone()
            for db in sorted(out.glob(f"{group}/*/run.sqlite"))]
        best = max(b for b, _ in finals)
        mean = float(np.mean([m for _, m in finals]))
        assert row[1:5] == ["4", "3", f"{best:.3f}", f"{mean:.3f}"], row
    assert any(f"python -m mjxevo.report {out}" in line for line in lines[start:])
    assert any("python -m mjxevo.render" in line and "--best" in line for line in lines[start:])


def _texts(fig) -> list[str]:
    out = [t.get_text() for t in fig.texts]
    if fig._suptitle is not None:
        out.append(fig._suptitle.get_text())
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()] + [t.get_text() for t in ax.get_xticklabels()]
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
    return out


def test_figures_define_their_symbols(smoke):
    """Catches: figures that use B and C without saying what they are, write '+-' for ±, and
    box plots without an x-axis label or the number of runs behind each box."""
    out, _ = smoke
    res, _ = report.compute(out)
    curves = report.curves_figure({"flat": {"B=1 C=4": res["curves_by_experiment"]["flat"]["b1-c4"]}}, report.CURVES_BY_EXPERIMENT_TITLE)
    boxes = report.boxes_figure(res["fitness_at_evaluations"])
    for fig in (curves, boxes):
        text = " ".join(_texts(fig))
        assert "B: learning budget" in text and "C: controller parameter sets per body" in text
        assert "+-" not in text
    assert "±" in report.CURVES_TITLE and "±" in report.CURVES_BY_EXPERIMENT_TITLE
    ax = boxes.axes[0]
    assert "learning budget B" in ax.get_xlabel()
    assert [t.get_text() for t in ax.get_xticklabels()] == ["B=1\nn=4", "B=5\nn=4"]
    md = report.markdown(res)
    assert "+-" not in md and "Mean ± std" in md
