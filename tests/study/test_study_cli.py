"""Study planning, bad input, resume/extension, and the Ray path (when ray is installed)."""

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from mjxevo import study

ROOT = Path(__file__).resolve().parents[2]
TINY = Path(__file__).with_name("tiny.toml")


def _gens(db: Path) -> int:
    with sqlite3.connect(db) as c:
        return c.execute("SELECT COUNT(*) FROM generations").fetchone()[0]


def test_paper_study_plan():
    groups = study.plan_study(study.load_study(ROOT / "experiments" / "paper.toml"))
    assert sorted(g.name for g in groups) == sorted(f"{e}-b{b}" for e in ("flat", "hills") for b in (1, 30, 50))
    runs = [r for g in groups for r in g.runs]
    assert len(runs) == 90
    assert {(r.terrain.name, r.learn.budget, r.control.n_controllers) for r in runs} == {
        (e, b, c) for e in ("flat", "hills") for b in (1, 30, 50) for c in (1, 4, 8)}
    for r in runs:
        assert r.generations == (9995 if r.learn.budget == 1 else 495)
        assert (r.evolve.population, r.evolve.offspring, r.terrain.hill_height, r.body.initial_modules_min) == (50, 10, 0.35, 5)
    assert {r.seed for r in runs} == set(range(5))


def test_paper10_is_paper_with_ten_seeds_and_its_dry_run_projects_it_beside_paper(tmp_path, capsys):
    """paper10.toml: paper.toml's 18 experiments with seeds 0-9 (180 runs; seeds 0-4 are
    paper.toml's runs, config for config).  Its dry run states the chain, B=50's 496
    generations x 46 sequential steps (50 evaluations, the 5 Latin-hypercube rows in one) =
    22,816, the same as paper.toml's, 1,800 bodies per step against paper.toml's 900, a projected
    time, and paper.toml's beside it.

    Catches: another seed range or any other difference from paper.toml; a chain counted in
    evaluations (496 x 50 = 24,800) or over one group; the width of one run or one group; no
    projection, or none for paper.toml beside it."""
    paper = [r for g in study.plan_study(study.load_study(ROOT / "experiments" / "paper.toml")) for r in g.runs]
    ten = [r for g in study.plan_study(study.load_study(ROOT / "experiments" / "paper10.toml")) for r in g.runs]
    assert len(ten) == 180 and {r.seed for r in ten} == set(range(10))
    assert [r for r in ten if r.seed < 5] == paper
    assert study.main([str(ROOT / "experiments" / "paper10.toml"), "--out", str(tmp_path / "s"), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "chain: 22,816 sequential steps (flat-b50, hills-b50); 1,800 bodies per step" in out
    step_900 = study.STEADY_STEP_S[900][0]  # measured on the card (not a SPEC number); 1,800 may be measured later
    widest = max(w for w in study.STEADY_STEP_S if w <= 1800)
    bound = "" if widest == 1800 else ">= "
    assert f"projected on the card: {bound}{22816 * study.STEADY_STEP_S[widest][0] / 3600:.1f} h (" in out
    assert f"paper.toml beside it (from the start): chain 22,816 steps, 900 bodies per step, projected {22816 * step_900 / 3600:.1f} h" in out
    assert not (tmp_path / "s").exists()


def test_paper_as_run_plan_has_150k_evaluations():
    groups = study.plan_study(study.load_study(ROOT / "experiments" / "paper-as-run.toml"))
    runs = [r for g in groups for r in g.runs]
    assert len(runs) == 90
    for r in runs:
        assert r.learn.budget * (50 + 10 * r.generations) == 150_000
        assert r.terrain.hill_height == 0.1225
        assert (r.body.initial_modules_min, r.body.initial_modules_max) == (10, 19)


@pytest.mark.parametrize("text, message", [
    ("budgets = [0]\n", "budget = 0: must be >= 1"),
    ("envs = ['moon']\n", "env = 'moon': allowed flat, hills"),
    ("bogus = 1\n", "unknown key 'bogus'"),
    ("budget = 3\n", "unknown key 'budget'"),
    ("[[experiment]]\nbudgets = [1]\n[[experiment]]\nbudgets = [1]\n", "already made by"),
    ("[[experiment]]\nfoo = 1\n", "#1: unknown key 'foo'"),
    ("[body]\nnope = 1\n", "[body]"),
    ("envs = [\n", "not valid TOML"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, text, message):
    f = tmp_path / "s.toml"
    f.write_text(text)
    assert study.main([str(f), "--out", str(tmp_path / "o"), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and message in err, err


def test_missing_file_exit_2(tmp_path, capsys):
    assert study.main([str(tmp_path / "none.toml"), "--out", str(tmp_path)]) == 2
    assert "no such study file" in capsys.readouterr().err


def test_resume_extends_and_continues(tmp_path):
    out = tmp_path / "s"
    assert study.main([str(TINY), "--out", str(out), "--quiet"]) == 0
    dbs = sorted(out.glob("*/*/run.sqlite"))
    assert len(dbs) == 4 and all(_gens(d) == 2 for d in dbs)
    longer = tmp_path / "longer.toml"
    longer.write_text(TINY.read_text().replace("generations = 1", "generations = 2"))
    groups = study.plan_study(study.load_study(longer))
    assert {study.run_status(out, g, c) for g in groups for c in g.runs} == {"partial"}
    assert study.main([str(longer), "--out", str(out), "--quiet"]) == 0
    assert all(_gens(d) == 3 for d in dbs)
    # a changed setting is refused, not silently mixed
    other = tmp_path / "other.toml"
    other.write_text(longer.read_text().replace("duration = 1.0", "duration = 1.5").replace("generations = 2", "generations = 3"))
    assert study.main([str(other), "--out", str(out), "--quiet"]) == 2


def test_ray_local_cluster(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "s"
    other = tmp_path / "other.toml"  # the same runs with another duration: every group must refuse to resume
    other.write_text(TINY.read_text().replace("duration = 1.0", "duration = 1.5").replace("generations = 1", "generations = 2"))
    script = (
        "import ray, sys\n"
        "from mjxevo import study\n"
        "ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)\n"
        f"rc = study.main([{str(TINY)!r}, '--out', {str(out)!r}, '--ray-address', 'auto', '--quiet'])\n"
        "print('RC1', rc, file=sys.stderr)\n"
        f"rc2 = study.main([{str(other)!r}, '--out', {str(out)!r}, '--ray-address', 'auto', '--quiet'])\n"
        "print('RC2', rc2, file=sys.stderr)\n"
        "sys.exit(rc)\n"
    )
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "2 CPUs" in p.stderr and "(2/2 streams)" in p.stderr
    assert "RC2 1" in p.stderr and p.stderr.count("FAILED") == 2 and "different config" in p.stderr, p.stderr[-3000:]
    dbs = sorted(out.glob("*/*/run.sqlite"))
    assert len(dbs) == 4 and all(_gens(d) == 2 for d in dbs)


def test_ray_missing_is_a_usage_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert study.main([str(TINY), "--out", str(tmp_path / "o"), "--ray-address", "auto"]) == 2
    assert "pip install 'mjxevo[ray]'" in capsys.readouterr().err


def test_resume_on_another_mujoco_version_is_refused(tmp_path, capsys):
    """A study whose runs were started on another MuJoCo (here one run's stored mujoco
    altered to 4.0.1) is refused as a whole, one line naming both versions, exit 2, before
    anything is written (not even the study file's copy); `test_resume_extends_and_continues`
    resumes one on its own version.

    Catches: no check in the study; a check that comes after the study folder is written (or
    only in the runs the stream opens)."""
    from importlib.metadata import version

    out = tmp_path / "s"
    assert study.main([str(TINY), "--out", str(out), "--quiet"]) == 0
    dbs = sorted(out.glob("*/*/run.sqlite"))
    with sqlite3.connect(dbs[-1]) as c:
        c.execute("UPDATE meta SET value = '4.0.1' WHERE key = 'mujoco_version'")
    longer = tmp_path / "longer.toml"
    longer.write_text(TINY.read_text().replace("generations = 1", "generations = 2"))
    capsys.readouterr()
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert study.main([str(longer), "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"error: --resume: {dbs[-1].parent} was run with mujoco 4.0.1, this Python has mujoco {version('mujoco')} "), err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
