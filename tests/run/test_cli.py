"""The main job on CPU: short runs per budget, kill -9 and resume == uninterrupted, bad input."""

import dataclasses
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mjxevo.run import main
from mjxevo.store import RunDatabase

SMALL = ["--population", "6", "--offspring", "4", "--duration", "1", "--backend", "mujoco", "--workers", "2", "--quiet"]


def _generations(db_path: Path) -> int:
    if not db_path.exists():
        return 0
    try:
        with sqlite3.connect(db_path, timeout=1) as conn:
            return conn.execute("SELECT COUNT(*) FROM generations").fetchone()[0]
    except sqlite3.Error:
        return 0


@pytest.mark.parametrize("budget", [1, 3, 30, 50])
def test_short_run_per_budget(tmp_path, budget):
    gens = 2 if budget < 30 else 1
    assert main(["--env", "hills", "--budget", str(budget), "--generations", str(gens), "--out", str(tmp_path), *SMALL]) == 0
    with RunDatabase(tmp_path / "c1-s0" / "run.sqlite") as db:
        stats = db.generation_stats()
        assert [s["generation"] for s in stats] == list(range(gens + 1))
        assert stats[-1]["bodies"] == 6 + gens * 4
        assert stats[-1]["evaluations"] == budget * (6 + gens * 4)
        pop = db.load_population(gens)
        assert len(pop) == 6
        assert all(r["n_evaluations"] == budget for r in pop)
        # every sample is stored, and the body's fitness is its best sample
        for r in pop:
            samples = db.load_samples(r["id"])
            assert len(samples) == budget
            assert max(f for f, _ in samples) == pytest.approx(r["fitness"])
        # "fitness of the best body per generation" in one SQL query
        best = db.conn.execute(
            "SELECT p.generation, MAX(i.fitness) FROM population p JOIN individuals i ON i.id = p.individual_id GROUP BY p.generation"
        ).fetchall()
        assert [round(b, 9) for _, b in best] == [round(s["best_fitness"], 9) for s in stats]



def _one_row_per_step(bodies, keys, cfg, size):
    """The reference: a chunk's learning as it was before its LHS rows shared one step: every
    proposal (an LHS row, then GP-UCB) one step of its own, told as it comes back."""
    import jax.numpy as jnp

    from mjxevo import lifetime
    from mjxevo.learn import bo

    n = len(bodies)
    dims = np.array([b.learn_dimension(lifetime.GENES_PER_SET) for b in bodies] + [0] * (size - n))
    dims[n:] = dims[0]
    config = lifetime.bo_config(cfg)
    state = bo.init_from_keys_jit(jnp.asarray(np.concatenate([keys, np.repeat(keys[:1], size - n, axis=0)])),
                                  jnp.asarray(np.arange(lifetime.D_MAX)[None, :] < dims[:, None]), config)
    if cfg.lamarckian and config.budget > 1:
        first = lifetime._inherited_batch(bodies, dims, size)
        state = dataclasses.replace(state, initial_design=state.initial_design.at[:, 0].set(jnp.asarray(first, state.initial_design.dtype)))
    nonfinite = np.zeros(size, int)
    for _ in range(config.budget):
        x = bo.propose_jit(state, config)
        f, bad = yield lifetime.Proposal(x, n)
        nonfinite[:n] += bad
        full = np.zeros(size)
        full[:n] = f
        state = bo.tell_jit(state, x, jnp.asarray(full, state.y.dtype))
    xs, ys, bx, by = (np.asarray(a, float) for a in (state.X, state.y, state.best_x, state.best_y))
    return [lifetime.BodyOutcome(float(by[i]) if np.isfinite(by[i]) else 0.0, bx[i, : dims[i]].copy(), xs[i, :, : dims[i]].copy(),
                                 ys[i].copy(), int(nonfinite[i])) for i in range(n)]


def test_lhs_rows_in_one_step_write_the_databases_of_one_row_per_step(tmp_path, monkeypatch):
    """Budgets 3, 5 and 30 on MuJoCo C: the stream (a study of the three) and the run path
    (`mjxevo.run`, lockstep) write, row for row, what a run writes whose LHS rows take one
    step each (the reference above, run by `mjxevo.run`), while a generation of B=30 takes
    28 steps (the study: 2 generations, 56 steps, 60 before), every step counted by
    `StreamRun.remaining_steps` and its evaluations (3 per body in the LHS step) by
    `remaining_evaluations`.  Generation 0 has two chunks, one with a padding row.

    Catches: LHS rows told to the GP in another order or with each other's fitness, a
    stream that hands a chunk another chunk's (or another row's) results when several
    chunks' LHS rows share one step, a lockstep path that evaluates one row of the LHS step
    only, padding rows evaluated, and step or evaluation counts that still count one
    evaluation per step (remaining_steps 60, flight_evaluations by steps)."""
    from mjxevo import lifetime, stream, study

    toml = tmp_path / "lhs.toml"
    toml.write_text('name = "lhs"\nenvs = ["hills"]\nbudgets = [3, 5, 30]\ncontrollers = [1]\nseeds = "0"\ngenerations = 1\n'
                    'population = 6\noffspring = 4\nduration = 0.2\nbackend = "mujoco"\nworkers = 2\naudit = "off"\n'
                    '[terrain]\nfirst_ridge = 0.45\n')
    counts = []  # per step: (stream.steps, rows, [(budget, remaining_steps, remaining_evaluations)] before and after)
    step = stream.Stream.step

    def counted(self):
        before = [(r.state.cfg.learn.budget, r.remaining_steps(), r.remaining_evaluations()) for r in self.runs]
        more = step(self)
        if more:
            counts.append((self.steps, self.last_rows, before, [(r.state.cfg.learn.budget, r.remaining_steps(), r.remaining_evaluations()) for r in self.runs]))
        return more

    monkeypatch.setattr(stream.Stream, "step", counted)
    assert study.main([str(toml), "--out", str(tmp_path / "stream"), "--quiet"]) == 0
    assert len(counts) == counts[-1][0] == 2 * 28, (len(counts), counts[-1][:2])
    assert [b[1] for _, _, before, _ in counts for b in before if b[0] == 30] == list(range(56, 0, -1))
    assert counts[0][2] == [(3, 6, 30), (5, 10, 50), (30, 56, 300)]
    assert counts[0][1] == 6 * (1 + 1 + 3)  # the first step: every body's first vector, B=30's three LHS rows
    for _, rows, before, after in counts:
        assert sum(b[2] - a[2] for b, a in zip(before, after)) == rows
    assert all(a[1:] == (0, 0) for a in counts[-1][3])
    monkeypatch.setattr(lifetime, "chunk_learning", _one_row_per_step)
    for b in (3, 5, 30):
        assert main(["--config", str(tmp_path / "stream" / f"hills-b{b}" / "group.toml"), "--audit", "off", "--quiet", "--out", str(tmp_path / "ref" / str(b))]) == 0
    monkeypatch.undo()
    assert main(["--config", str(tmp_path / "stream" / "hills-b30" / "group.toml"), "--audit", "off", "--quiet", "--out", str(tmp_path / "run")]) == 0
    for new, b in [(tmp_path / "stream" / f"hills-b{b}", b) for b in (3, 5, 30)] + [(tmp_path / "run", 30)]:
        with RunDatabase(new / "c1-s0" / "run.sqlite") as x, RunDatabase(tmp_path / "ref" / str(b) / "c1-s0" / "run.sqlite") as y:
            dx, dy = x.dump_deterministic(), y.dump_deterministic()
        assert len(dx["samples"]) == (6 + 4) * b
        for table in dx:
            assert dx[table] == dy[table], (new, table)

def test_several_seeds_and_controller_counts_in_one_process(tmp_path):
    assert main(["--env", "flat", "--budget", "3", "--seeds", "0-1", "--controllers", "1,4", "--generations", "1", "--out", str(tmp_path), *SMALL]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["c1-s0", "c1-s1", "c4-s0", "c4-s1"]
    fits = []
    for n in names:
        with RunDatabase(tmp_path / n / "run.sqlite") as db:
            fits.append(tuple(s["mean_fitness"] for s in db.generation_stats()))
    assert len(set(fits)) == 4  # independent runs, not copies


def test_kill9_and_resume_equals_uninterrupted(tmp_path):
    args = ["--env", "flat", "--budget", "3", "--generations", "6", *SMALL]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "mjxevo.run", *args, "--out", str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    db_path = killed / "c1-s0" / "run.sqlite"
    deadline = time.time() + 240
    while _generations(db_path) < 3 and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = _generations(db_path)
    assert 3 <= done_before < 7
    assert main(["--out", str(killed), "--resume", "--workers", "2", "--quiet"]) == 0  # the stored config, no flags repeated
    whole = tmp_path / "whole"
    assert main([*args, "--out", str(whole)]) == 0
    with RunDatabase(db_path) as a, RunDatabase(whole / "c1-s0" / "run.sqlite") as b:
        da, db_ = a.dump_deterministic(), b.dump_deterministic()
        assert da.keys() == db_.keys()
        for table in da:
            assert da[table] == db_[table], table
        assert len(da["generations"]) == 7


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "moon"], "--env 'moon': allowed flat, hills"),
        (["--budget", "0"], "--budget 0"),
        (["--controllers", "9"], "--controllers 9: allowed 1..8"),
        (["--seeds", "a-b"], "--seeds"),
        (["--offspring", "3"], "--offspring 3"),
        (["--backend", "cuda"], "--backend 'cuda': allowed auto, mjx, warp, mujoco"),
        (["--physics", "turbo"], "--physics 'turbo': allowed"),
        (["--learner", "sgd"], "--learner 'sgd': allowed"),
        (["--seed", "1", "--seeds", "0-2"], "--seed and --seeds"),
        (["--hill-height", "3"], "--hill-height 3"),
    ],
)
def test_bad_flags_exit_2_with_one_line(capsys, tmp_path, argv, message):
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "x").exists()


def test_bad_terrain_settings_in_a_config_file_exit_2(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[terrain]\nhill_geometry = "boxes"\n')
    assert main(["--config", str(cfg), "--env", "hills", "--hill-height", "0.6", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "45 degrees" in err[0]
    cfg.write_text('[terrain]\nhill_geometry = "mesh"\n')
    assert main(["--config", str(cfg), "--out", str(tmp_path / "x")]) == 2
    assert "allowed auto, hfield, boxes" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_existing_output_needs_resume_and_same_config(tmp_path, capsys):
    base = ["--env", "flat", "--budget", "1", "--generations", "1", "--out", str(tmp_path), *SMALL]
    assert main(base) == 0
    before = (tmp_path / "c1-s0" / "run.sqlite").read_bytes()
    assert main(base) == 2
    assert "--resume" in capsys.readouterr().err
    changed = [a if a != "hills" else a for a in base]
    changed[1] = "hills"
    assert main([*changed, "--resume"]) == 2
    assert "different config" in capsys.readouterr().err
    assert (tmp_path / "c1-s0" / "run.sqlite").read_bytes() == before


def test_corrupt_database_and_a_run_without_checkpoints(tmp_path, capsys):
    """The database is a run's whole state: a resume needs no checkpoint folder (older runs
    wrote orbax checkpoints; one deleted used to refuse the resume) and continues from the
    database's last generation without writing any committed row again.  A corrupt database
    is one line, exit 2.

    Catches a resume that still reads its state from a checkpoint (refused here, or back to an
    older generation, whose rows it would compute and write again: the timing rows differ)."""
    base = ["--env", "flat", "--budget", "1", "--out", str(tmp_path), *SMALL]
    assert main([*base, "--generations", "1"]) == 0
    shutil.rmtree(tmp_path / "c1-s0" / "checkpoint", ignore_errors=True)
    with RunDatabase(tmp_path / "c1-s0" / "run.sqlite") as db:
        before = {t: sorted(db.conn.execute(f"SELECT * FROM {t}").fetchall(), key=repr) for t in ("individuals", "timing", "generations")}
    assert main([*base, "--generations", "2", "--resume"]) == 0
    with RunDatabase(tmp_path / "c1-s0" / "run.sqlite") as db:
        after = {t: sorted(db.conn.execute(f"SELECT * FROM {t}").fetchall(), key=repr) for t in before}
        assert db.last_complete_generation() == 2
    for table, rows in before.items():
        assert set(rows) <= set(after[table]), table
    (tmp_path / "c1-s0" / "run.sqlite").write_bytes(b"not a database at all" * 100)
    assert main([*base, "--generations", "2", "--resume"]) == 2
    assert "run database" in capsys.readouterr().err


def test_config_file_and_unknown_keys(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('env = "hills"\nbudget = 1\ngenerations = 1\n[terrain]\nhill_height = 0.1225\n')
    assert main(["--config", str(cfg), "--out", str(tmp_path / "o"), *SMALL]) == 0
    import json

    with RunDatabase(tmp_path / "o" / "c1-s0" / "run.sqlite") as db:
        stored = json.loads(db.get_meta("config"))
        physics, self_collision = json.loads(db.get_meta("physics")), json.loads(db.get_meta("self_collision"))
    assert stored["terrain"]["hill_height"] == 0.1225 and stored["terrain"]["name"] == "hills"
    # The meta states the physics the run had: the preset's values (not only its name) and
    # robot self-collision (on by default, SPEC 1).  Catches a meta that names the preset only.
    assert physics["name"] == stored["physics"] and {"timestep", "integrator", "iterations", "cone"} <= set(physics)
    assert physics == stored["physics_settings"] and self_collision is True
    cfg.write_text('[terrain]\nheight = 3\n')
    assert main(["--config", str(cfg), "--out", str(tmp_path / "p"), *SMALL]) == 2
    assert "unknown config key 'height'" in capsys.readouterr().err


def test_evosearch_inherits_and_lamarckian_writes_back(tmp_path):
    import json

    import numpy as np

    from mjxevo.body import Body

    assert main(["--env", "flat", "--budget", "1", "--learner", "evosearch", "--generations", "1", "--out", str(tmp_path / "evo"), *SMALL]) == 0
    with RunDatabase(tmp_path / "evo" / "c1-s0" / "run.sqlite") as db:
        for r in db.load_population(1):
            body = Body.from_json(r["genotype"])
            used = body.used_controller_sets() or [0]
            # evosearch evaluates the body's own genes: its one sample is its genotype
            assert np.allclose(np.asarray(body.controller_genes)[used].reshape(-1), r["learned_params"])
    assert main(["--env", "flat", "--budget", "3", "--lamarckian", "--generations", "1", "--out", str(tmp_path / "lam"), *SMALL]) == 0
    with RunDatabase(tmp_path / "lam" / "c1-s0" / "run.sqlite") as db:
        rows = db.load_population(1)
        for r in rows:
            body = Body.from_json(r["genotype"])
            used = body.used_controller_sets() or [0]
            assert np.allclose(np.asarray(body.controller_genes)[used].reshape(-1), r["learned_params"])
        stored = json.loads(db.get_meta("config"))
        assert stored["learn"]["lamarckian"] is True


def test_config_from_another_version_is_refused(tmp_path, capsys):
    import json

    base = ["--env", "flat", "--budget", "1", "--generations", "1", "--out", str(tmp_path), *SMALL]
    assert main(base) == 0
    db_path = tmp_path / "c1-s0" / "run.sqlite"
    with RunDatabase(db_path) as db:
        stored = json.loads(db.get_meta("config"))
        stored["config_version"] = 999
        db.write_meta(config=stored)
    before = db_path.read_bytes()
    assert main([*base, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "config version 999" in err and len(err.strip().splitlines()) == 1
    assert db_path.read_bytes() == before


def test_auto_backend_says_in_one_line_what_it_picked_and_why(tmp_path, capsys):
    """Catches: auto resolving silently, or to another backend than the one it names."""
    argv = ["--env", "flat", "--budget", "1", "--generations", "0", "--population", "2", "--offspring", "2",
            "--duration", "0.2", "--workers", "1", "--backend", "auto", "--out", str(tmp_path)]
    assert main(argv) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("--backend auto")]
    assert lines == ["--backend auto -> mujoco: no GPU/TPU: MuJoCo C on the CPU cores"]  # this machine has none
    with RunDatabase(tmp_path / "c1-s0" / "run.sqlite") as db:
        assert json.loads(db.get_meta("config"))["backend"] == "mujoco"


def _set_meta(db_path: Path, **values) -> None:
    """Set (a value) or delete (None) meta keys of a run database, as another version would have left them."""
    with sqlite3.connect(db_path) as conn:
        for key, value in values.items():
            conn.execute("DELETE FROM meta WHERE key = ?", (key,))
            if value is not None:
                conn.execute("INSERT INTO meta(key, value) VALUES (?, ?)", (key, value))


def test_resume_on_another_mujoco_version_is_refused(tmp_path, capsys):
    """A run stores the mujoco and mujoco-mjx it was started with; --resume on another version
    of either is one line naming the stored and the running version and the pip command that
    installs the stored one, exit 2, and the database untouched.  The same version resumes; a
    database written before the versions were stored resumes too, with a one-line warning.

    Catches: no check (a 4.0.1 run resumed on this MuJoCo); mujoco-mjx not checked; a check
    that refuses the run's own version, or a database without the keys; no warning for one;
    another JAX (stored since, for the learners' numbers) refused, or resumed without a warning."""
    from importlib.metadata import version

    running, running_mjx = version("mujoco"), version("mujoco-mjx")
    base = ["--env", "flat", "--budget", "1", "--out", str(tmp_path), *SMALL]
    assert main([*base, "--generations", "1"]) == 0
    db_path = tmp_path / "c1-s0" / "run.sqlite"
    for key, old, line in [("mujoco_version", "4.0.1", f"mujoco 4.0.1, this Python has mujoco {running} "),
                           ("mujoco_mjx_version", "3.17.0", f"mujoco-mjx 3.17.0, this Python has mujoco-mjx {running_mjx} ")]:
        _set_meta(db_path, **{key: old})
        before = db_path.read_bytes()
        assert main([*base, "--generations", "2", "--resume"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --resume: ") and line in err[0], err
        assert f"pip install {key.removesuffix('_version').replace('_', '-')}=={old}" in err[0], err
        assert db_path.read_bytes() == before
        _set_meta(db_path, **{key: running if key == "mujoco_version" else running_mjx})
    assert main([*base, "--generations", "2", "--resume"]) == 0
    assert _generations(db_path) == 3 and capsys.readouterr().err == ""
    _set_meta(db_path, mujoco_version=None, mujoco_mjx_version=None)  # as written before 2026-12-25
    assert main([*[a for a in base if a != "--quiet"], "--generations", "3", "--resume"]) == 0
    assert _generations(db_path) == 4
    warning = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warning) == 1 and "no MuJoCo version" in warning[0] and f"mujoco {running}" in warning[0], warning
    # Another JAX (the learners' numbers) resumes, with one line naming the stored and the running version.
    _set_meta(db_path, mujoco_version=running, mujoco_mjx_version=running_mjx, jax_version="0.0.1")
    assert main([*[a for a in base if a != "--quiet"], "--generations", "4", "--resume"]) == 0
    assert _generations(db_path) == 5
    warning = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning: ")]
    assert len(warning) == 1 and f"run with jax 0.0.1, this Python has jax {version('jax')}" in warning[0], warning


def test_a_lockstep_group_refuses_another_mujoco_version_too(tmp_path):
    """RunState checks the stored versions itself, whoever resumes (`run_group` as the study's
    groups schedule and the benches call it, not only the command line).

    Catches a check made by the command line only."""
    from mjxevo.run.config import UsageError, configs_from_args
    from mjxevo.run.cli import build_parser
    from mjxevo.run.group import run_group

    argv = ["--env", "flat", "--budget", "1", "--generations", "1", "--out", str(tmp_path), *SMALL]
    assert main(argv) == 0
    _set_meta(tmp_path / "c1-s0" / "run.sqlite", mujoco_mjx_version="3.17.0")
    configs, host = configs_from_args(build_parser().parse_args(argv))
    with pytest.raises(UsageError, match="was run with mujoco-mjx 3.17.0"):
        run_group(configs, tmp_path, resume=True, workers=1, quiet=True)
