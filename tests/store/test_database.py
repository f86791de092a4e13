"""RunDatabase: commits, atomicity, resume truncation, schema checks, export, crash safety."""

from __future__ import annotations

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mjxevo.body.genotype import Body
from mjxevo.config import BodyConfig, EvolveConfig
from mjxevo.evolve import initial_population, make_offspring, select_survivors
from mjxevo.store import BEST_PER_GENERATION_SQL, SCHEMA_VERSION, TABLES, RunDatabase

REPO = Path(__file__).resolve().parents[2]
POP, OFF = 8, 4
EVOLVE = EvolveConfig(population=POP, offspring=OFF)
BODY = BodyConfig()


def _individual(rng, ind_id, gen, body, parents=(None, None), mutation=None, budget=3):
    dim = body.learn_dimension()
    samples = [(float(rng.normal()), rng.random(dim).tolist()) for _ in range(budget)]
    best = max(range(budget), key=lambda i: samples[i][0])
    return {
        "id": ind_id,
        "generation": gen,
        "parent1": parents[0],
        "parent2": parents[1],
        "mutation": mutation,
        "genotype": body,
        "n_modules": body.n_modules,
        "n_hinges": body.n_hinges,
        "learn_dim": dim,
        "fitness": samples[best][0],
        "n_evaluations": budget,
        "learned_params": samples[best][1],
        "nonfinite": 0,
        "backend": "fake",
        "samples": samples,
    }


def _fake_run(db: RunDatabase, seed: int, generations: int, timing_seed: int = 0) -> list[dict]:
    """A small synthetic run (fitness = random samples); returns what was committed per generation."""
    rng = np.random.default_rng(seed)
    trng = np.random.default_rng(timing_seed)  # timing differs between "runs" on purpose
    db.write_meta(config={"evolve": {"population": POP, "offspring": OFF}}, seed=seed)
    bodies = initial_population(rng, POP, BODY, 4)
    inds = [_individual(rng, i, 0, b) for i, b in enumerate(bodies)]
    pop_ids = [d["id"] for d in inds]
    fitness = {d["id"]: d["fitness"] for d in inds}
    evals = sum(d["n_evaluations"] for d in inds)
    committed = []
    db.commit_generation(0, inds, pop_ids, {"evaluations": evals, "bodies": len(inds), "bound_hits": 0, "nonfinite": 0},
                         {"wall_s": float(trng.random()), "evals_per_s": 1.0, "compiles": 1})
    committed.append({"pop": list(pop_ids), "fitness": [fitness[i] for i in pop_ids]})
    next_id = len(inds)
    by_id = {d["id"]: d for d in inds}
    for gen in range(1, generations + 1):
        pop_bodies = [Body.from_json(by_id[i]["genotype"].to_json()) for i in pop_ids]
        off = make_offspring(rng, pop_bodies, np.array([fitness[i] for i in pop_ids]), BODY, EVOLVE)
        new = []
        for o in off:
            d = _individual(rng, next_id, gen, o.body, (pop_ids[o.parents[0]], pop_ids[o.parents[1]]), o.mutation)
            new.append(d)
            by_id[next_id] = d
            fitness[next_id] = d["fitness"]
            next_id += 1
        all_ids = pop_ids + [d["id"] for d in new]
        keep = select_survivors(rng, np.array([fitness[i] for i in all_ids]), POP, 4)
        pop_ids = [all_ids[k] for k in keep]
        evals += sum(d["n_evaluations"] for d in new)
        db.commit_generation(
            gen, new, pop_ids,
            {"evaluations": evals, "bodies": next_id, "bound_hits": sum(o.bound_hit for o in off), "nonfinite": 0},
            {"wall_s": float(trng.random()), "evals_per_s": float(trng.random()), "compiles": 0},
        )
        committed.append({"pop": list(pop_ids), "fitness": [fitness[i] for i in pop_ids]})
    return committed


def test_commit_and_reload(tmp_path):
    path = tmp_path / "run.sqlite"
    with RunDatabase(path) as db:
        committed = _fake_run(db, seed=1, generations=4)
    with RunDatabase(path) as db:
        assert db.last_complete_generation() == 4
        assert db.get_meta("schema_version") == str(SCHEMA_VERSION) and db.get_meta("seed") == "1"
        for gen, c in enumerate(committed):
            rows = db.load_population(gen)
            assert [r["id"] for r in rows] == c["pop"]  # stored order
            assert [r["fitness"] for r in rows] == c["fitness"]
            for r in rows:
                body = Body.from_json(r["genotype"])
                assert body.is_valid() and body.n_modules == r["n_modules"]
                samples = db.load_samples(r["id"])
                assert len(samples) == r["n_evaluations"]
                assert max(s[0] for s in samples) == r["fitness"]
                best = max(samples, key=lambda s: s[0])
                assert best[1] == r["learned_params"]
        stats = db.generation_stats()
        assert [s["bodies"] for s in stats] == [POP + OFF * g for g in range(5)]
        assert all(s["mean_fitness"] == pytest.approx(np.mean(c["fitness"])) for s, c in zip(stats, committed))
        assert all(s["median_fitness"] == pytest.approx(np.median(c["fitness"])) for s, c in zip(stats, committed))
        assert db.max_individual_id() == POP + OFF * 4 - 1


def test_best_per_generation_query(tmp_path):
    with RunDatabase(tmp_path / "run.sqlite") as db:
        committed = _fake_run(db, seed=2, generations=5)
        expected = [(g, max(c["fitness"])) for g, c in enumerate(committed)]
        assert db.best_per_generation() == expected
        assert db.best_per_generation(from_population=True) == expected
        assert db.conn.execute(BEST_PER_GENERATION_SQL).fetchall() == expected
        doc_sql = "SELECT generation, best_fitness FROM generations ORDER BY generation"
        assert db.conn.execute(doc_sql).fetchall() == expected


def test_commit_is_atomic(tmp_path):
    path = tmp_path / "run.sqlite"
    with RunDatabase(path) as db:
        _fake_run(db, seed=3, generations=2)
        before = db.dump_deterministic()
        good = _individual(np.random.default_rng(0), 1000, 3, initial_population(np.random.default_rng(0), 1, BODY, 1)[0])
        bad = dict(good, id=1001, genotype=object())  # no to_json: fails after `good` was inserted
        with pytest.raises(AttributeError):
            db.commit_generation(3, [good, bad], [1000, 1001], {"evaluations": 1, "bodies": 1})
        # Population referring to a missing individual: rejected after rows were written.
        with pytest.raises(ValueError):
            db.commit_generation(3, [good], [1000, 424242], {"evaluations": 1, "bodies": 1})
        # Duplicate generation: the generations insert fails last.
        with pytest.raises(sqlite3.IntegrityError):
            db.commit_generation(2, [dict(good, generation=2)], [1000], {"evaluations": 1, "bodies": 1})
        assert db.dump_deterministic() == before
        assert db.last_complete_generation() == 2
        assert db.conn.execute("SELECT COUNT(*) FROM individuals WHERE id >= 1000").fetchone()[0] == 0
        # And a correct commit still works afterwards.
        db.commit_generation(3, [good], [1000], {"evaluations": 1, "bodies": 1})
        assert db.last_complete_generation() == 3


def test_truncate_after(tmp_path):
    path = tmp_path / "run.sqlite"
    with RunDatabase(path) as db:
        _fake_run(db, seed=4, generations=5)
        db.truncate_after(2)
        assert db.last_complete_generation() == 2
        for table in ("individuals", "population", "generations", "timing"):
            assert db.conn.execute(f"SELECT MAX(generation) FROM {table}").fetchone()[0] == 2
        n_ind = db.conn.execute("SELECT COUNT(*) FROM individuals").fetchone()[0]
        assert n_ind == POP + 2 * OFF
        orphans = db.conn.execute(
            "SELECT COUNT(*) FROM samples WHERE individual_id NOT IN (SELECT id FROM individuals)"
        ).fetchone()[0]
        assert orphans == 0
        assert db.max_individual_id() == n_ind - 1
        db.truncate_after(None)
        assert db.last_complete_generation() is None


def test_resume_after_truncate_reproduces_run(tmp_path):
    # Same seed -> identical deterministic tables; timing is allowed to differ.
    a, b = RunDatabase(tmp_path / "a.sqlite"), RunDatabase(tmp_path / "b.sqlite")
    _fake_run(a, seed=5, generations=3, timing_seed=1)
    _fake_run(b, seed=5, generations=3, timing_seed=2)
    assert a.dump_deterministic() == b.dump_deterministic()
    assert a.conn.execute("SELECT * FROM timing").fetchall() != b.conn.execute("SELECT * FROM timing").fetchall()
    c = RunDatabase(tmp_path / "c.sqlite")
    _fake_run(c, seed=6, generations=3)
    assert c.dump_deterministic()["individuals"] != a.dump_deterministic()["individuals"]
    for db in (a, b, c):
        db.close()


def test_schema_version_mismatch(tmp_path):
    path = tmp_path / "run.sqlite"
    RunDatabase(path).close()
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match=rf"999.*{SCHEMA_VERSION}"):
        RunDatabase(path)
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT)")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="schema_version"):
        RunDatabase(other)


def test_export_csv(tmp_path):
    with RunDatabase(tmp_path / "run.sqlite") as db:
        _fake_run(db, seed=7, generations=3)
        paths = db.export_csv(tmp_path / "csv")
        assert set(paths) == set(TABLES)
        for table, path in paths.items():
            assert path.exists()
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            n = db.conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
            assert len(rows) == n + 1  # header
            assert rows[0] == [d[1] for d in db.conn.execute(f"PRAGMA table_info({table})")]
        with open(paths["individuals"], newline="") as fh:
            first = next(csv.DictReader(fh))
        assert Body.from_json(first["genotype"]).is_valid()
        assert json.loads(first["learned_params"])


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from mjxevo.body.genotype import random_body
    from mjxevo.store import RunDatabase

    class Stall:
        def to_json(self):
            print("READY", flush=True)
            time.sleep(120)

    db = RunDatabase(sys.argv[1], journal_mode=sys.argv[2])
    db.conn.execute("PRAGMA cache_size=20")  # tiny page cache: dirty pages spill into the file
    rng = np.random.default_rng(0)
    body = random_body(rng, 6, 1)
    big = [{"id": 5000 + i, "generation": 99, "genotype": body, "fitness": 1.0,
            "samples": [(1.0, rng.random(50).tolist()) for _ in range(200)]} for i in range(20)]
    stall = {"id": 9999, "generation": 99, "genotype": Stall()}
    db.commit_generation(99, big + [stall], [5000], {"evaluations": 1, "bodies": 1})
    """
)


@pytest.mark.parametrize("journal_mode", ["DELETE", "WAL"])
def test_kill_mid_commit_keeps_previous_generations(tmp_path, journal_mode):
    path = tmp_path / "run.sqlite"
    with RunDatabase(path, journal_mode=journal_mode) as db:
        _fake_run(db, seed=8, generations=2)
        before = db.dump_deterministic()
        size_before = path.stat().st_size
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(path), journal_mode],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "READY", proc.stderr.read()
        # Evidence that the killed transaction really wrote to disk (not only to memory).
        if journal_mode == "DELETE":
            assert Path(str(path) + "-journal").exists()
            assert path.stat().st_size > size_before
        else:
            assert Path(str(path) + "-wal").stat().st_size > 0
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with RunDatabase(path, journal_mode=journal_mode) as db:
        assert db.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert db.last_complete_generation() == 2
        assert db.dump_deterministic() == before
        assert db.conn.execute("SELECT COUNT(*) FROM individuals WHERE generation = 99").fetchone()[0] == 0
        assert len(db.load_population(2)) == POP


def test_meta_stores_the_simulators_versions_without_importing_them(tmp_path):
    """write_meta records mujoco's, mujoco-mjx's, JAX's and jaxlib's and (installed here with the
    dev extra) warp-lang's versions as installed, read from their metadata: no simulator is imported for
    it (warp takes seconds to import, and only its backend needs it).

    Catches: a write_meta without the versions, versions taken from another place than the
    installed distributions, and versions read by importing the libraries."""
    import subprocess
    import sys
    from importlib.metadata import PackageNotFoundError, version

    try:
        warp = version("warp-lang")
    except PackageNotFoundError:  # an install without the warp extra: no key
        warp = None
    with RunDatabase(tmp_path / "run.sqlite") as db:
        db.write_meta(config={"x": 1}, seed=0)
        assert db.get_meta("mujoco_version") == version("mujoco")
        assert db.get_meta("mujoco_mjx_version") == version("mujoco-mjx")
        assert db.get_meta("warp_lang_version") == warp
        assert db.get_meta("jax_version") == version("jax") and db.get_meta("jaxlib_version") == version("jaxlib")
    probe = ("import sys; from mjxevo.store import library_versions; v = library_versions(); "
             "print(sorted(v), [m for m in ('mujoco', 'warp', 'jax') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.strip()
    keys = ["jax_version", "jaxlib_version", "mujoco_mjx_version", "mujoco_version"] + (["warp_lang_version"] if warp else [])
    assert out == f"{keys} []", out
