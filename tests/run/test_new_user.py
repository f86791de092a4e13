"""What a new user hits (issue 13): config files, bad values, --out, --resume, progress, kill -9
and the end of a run.  Each test names the wrong implementation it catches."""

import dataclasses
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
import typing
from pathlib import Path

import pytest

from mjxevo import config as C
from mjxevo import run as R
from mjxevo.run import main
from mjxevo.store import RunDatabase

ROOT = Path(__file__).resolve().parents[2]
FAST = ["--backend", "mujoco", "--workers", "2", "--quiet"]


def _stored(folder: Path) -> dict:
    with RunDatabase(folder / "run.sqlite") as db:
        return json.loads(db.get_meta("config"))


def _stats(folder: Path) -> list[dict]:
    with RunDatabase(folder / "run.sqlite") as db:
        return db.generation_stats()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# ---- 1. values in a --config table are used ------------------------------------------------------


def test_config_table_values_are_used(tmp_path):
    """Catches: top-level defaults (population 50, budget 30, learner, lamarckian, env, the
    controller count) written over the values of [evolve] [learn] [terrain] [control] tables."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('[evolve]\npopulation = 7\noffspring = 4\ngenerations = 1\n[learn]\nbudget = 2\nlearner = "evosearch"\nlamarckian = true\n'
                   '[terrain]\nname = "hills"\nhill_height = 0.2\n[control]\nduration = 1.0\nn_controllers = 2\n')
    assert main(["--config", str(cfg), "--out", str(tmp_path / "o"), *FAST]) == 0
    run = tmp_path / "o" / "c2-s0"  # [control] n_controllers = 2 names the run
    stored = _stored(run)
    assert (stored["evolve"]["population"], stored["evolve"]["offspring"], stored["generations"]) == (7, 4, 1)
    assert (stored["learn"]["budget"], stored["learn"]["learner"], stored["learn"]["lamarckian"]) == (2, "evosearch", True)
    assert stored["terrain"]["name"] == "hills"
    assert (stored["terrain"]["hill_height"], stored["control"]["duration"]) == (0.2, 1.0)
    stats = _stats(run)
    assert [s["bodies"] for s in stats] == [7, 11]  # generation 0 evaluated 7 bodies, not 50
    assert stats[-1]["evaluations"] == 11  # evosearch: one evaluation per body (bo would spend the budget, 2)


def test_flag_overrides_file_with_a_note_and_file_keys_must_agree(tmp_path, capsys):
    """Catches: a flag silently ignored (or the file silently ignored) when both give a value,
    and a file whose top-level key and table key disagree being run with either one."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("budget = 1\ngenerations = 0\n[evolve]\npopulation = 9\n[control]\nduration = 1.0\n")
    assert main(["--config", str(cfg), "--population", "5", "--out", str(tmp_path / "o"), "--backend", "mujoco", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert "note: the command line overrides" in err and "[evolve] population = 9" in err
    assert _stored(tmp_path / "o" / "c1-s0")["evolve"]["population"] == 5
    cfg.write_text("population = 20\n[evolve]\npopulation = 10\n")
    assert main(["--config", str(cfg), "--out", str(tmp_path / "p"), *FAST]) == 2
    line = _one_error_line(capsys)
    assert "population = 20" in line and "[evolve] population = 10" in line and "disagree" in line
    assert not (tmp_path / "p").exists()


# ---- 2. every value is validated before anything is written ---------------------------------------


def _leaf_fields(cls, prefix=()):
    for f in dataclasses.fields(cls):
        hint = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _leaf_fields(hint, (*prefix, f.name))
        else:
            yield (*prefix, f.name), hint


_SECTIONS = {"body": C.BodyConfig, "terrain": C.TerrainConfig, "control": C.ControlConfig, "learn": C.LearnConfig,
             "evolve": C.EvolveConfig, "fitness": C.FitnessConfig}
_ALL_LEAVES = [((section, *path), hint) for section, cls in _SECTIONS.items() for path, hint in _leaf_fields(cls)]


def _wrong_type(hint):
    """A TOML value of the wrong type for a field annotated ``hint``."""
    return '"x"' if hint is not str else "1"


@pytest.mark.parametrize("path, hint", _ALL_LEAVES, ids=[".".join(p) for p, _ in _ALL_LEAVES])
def test_every_config_value_is_type_checked(tmp_path, capsys, path, hint):
    """Catches: any config field whose value is passed on unchecked (kappa = "high" reached a
    JAX TypeError in generation 0; duration = "long" a worker traceback)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[{'.'.join(path[:-1])}]\n{path[-1]} = {_wrong_type(hint)}\n")
    assert main(["--config", str(cfg), "--out", str(tmp_path / "o"), *FAST]) == 2
    line = _one_error_line(capsys)
    assert f"[{'.'.join(path[:-1])}] {path[-1]} = " in line, line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text, message", [
    ("population = 10.5\n", "population = 10.5: must be an integer"),
    ('population = "ten"\n', "population = 'ten': must be an integer"),
    ("[evolve]\npopulation = 10.5\n", "[evolve] population = 10.5: must be an integer"),
    ("[evolve]\npopulation = 1\n", "must be >= 2"),
    ("[evolve]\noffspring = 3\n", "must be an even number >= 2"),
    ("[evolve]\np_add = 1.5\n", "allowed [0, 1]"),
    ("[evolve]\np_add = 0.5\np_remove = 0.5\np_switch = 0.5\n", "must be <= 1"),
    ("[learn]\nkappa = -1.0\n", "[learn] kappa = -1.0"),
    ("[learn]\nbudget = 0\n", "[learn] budget = 0: must be >= 1"),
    ('[learn]\nlearner = "sgd"\n', "allowed bo, evosearch"),
    ('[learn]\nlamarckian = "yes"\n', "must be true or false"),
    ("[control]\nduration = 0\n", "[control] duration = 0: allowed (0, 600]"),
    ("[control]\nn_controllers = 9\n", "allowed 1..8"),
    ("[control]\ngenes_per_set = 4\n", "allowed 5"),
    ('[terrain]\nhill_profile = "square"\n', "allowed triangle, sine"),
    ("[terrain]\ngrid_step = 0\n", "[terrain] grid_step = 0"),
    ("[terrain]\nhill_height = nan\n", "finite"),
    ("[body]\ninitial_modules_min = 11\n", "initial_modules_min 11 > initial_modules_max 10"),
    ("[body.geometry]\ncore_size = 0\n", "[body.geometry] core_size = 0: must be > 0"),
    ("[body.geometry]\nservo1_size = [1, 2]\n", "must be a list of 3 numbers"),
    ("[fitness]\nspawn_clearance = -1\n", "[fitness] spawn_clearance = -1"),
    ("workers = 0\n", "workers = 0: must be an integer >= 1"),
    ('seeds = "5-2"\n', "the range 5-2 is reversed"),
    ('physics = "coarse"\n[control]\ncontrol_dt = 0.015\n', "does not divide the control period"),
])
def test_config_ranges_and_allowed_values(tmp_path, capsys, text, message):
    """Catches: out-of-range or disallowed values accepted (population 10.5 was run as 50)."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    assert main(["--config", str(cfg), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert message in _one_error_line(capsys)
    assert not (tmp_path / "o").exists()


def test_every_numeric_or_text_field_has_a_rule():
    """Catches: a new config field added without a range or allowed values (only its type
    would be checked).  Booleans need none."""
    missing = [f"{cls.__name__}.{f.name}" for cls in (*_SECTIONS.values(), C.ModuleGeometry, C.PhysicsConfig, R.RunConfig)
               for f in dataclasses.fields(cls)
               if not dataclasses.is_dataclass(typing.get_type_hints(cls)[f.name]) and typing.get_type_hints(cls)[f.name] is not bool
               and f.name not in C.RULES.get(cls.__name__, {})]
    assert missing == []


def test_a_run_that_completed_no_generation_does_not_block_the_rerun(tmp_path, monkeypatch, capsys):
    """Catches: a run folder left by a failure in generation 0 refusing the corrected command
    ("already holds a run") and --resume ("different config")."""
    out = tmp_path / "o"
    small = ["--budget", "1", "--generations", "1", "--population", "6", "--offspring", "4", "--out", str(out), *FAST]

    def broken(*a, **k):
        raise RuntimeError("first generation failed")

    monkeypatch.setattr(R.group, "step_generation", broken)  # where run_group looks it up
    with pytest.raises(RuntimeError):
        main([*small, "--duration", "2"])
    with sqlite3.connect(out / "c1-s0" / "run.sqlite") as conn:  # a run folder with a stored config and no generation
        assert conn.execute("SELECT COUNT(*) FROM generations").fetchone()[0] == 0
        assert conn.execute("SELECT COUNT(*) FROM meta WHERE key = 'config'").fetchone()[0] == 1
    monkeypatch.undo()
    assert main([*small, "--duration", "1"]) == 0  # another config, no --resume
    assert _stored(out / "c1-s0")["control"]["duration"] == 1.0 and len(_stats(out / "c1-s0")) == 2
    capsys.readouterr()


# ---- 3. --out naming a file -------------------------------------------------------------------------


def test_out_naming_a_file_is_one_line_exit_2(tmp_path, capsys):
    """Catches: NotADirectoryError / FileExistsError / IsADirectoryError tracebacks when an
    output path names a file where a folder belongs (or the reverse), in every command."""
    from mjxevo import export, render, report, study

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for argv in (["--out", str(a_file)], ["--out", str(a_file / "sub")], ["--out", str(a_file), "--resume"]):
        assert main([*argv, "--quiet"]) == 2
        assert "is a file" in _one_error_line(capsys)
    tiny = ROOT / "tests" / "study" / "tiny.toml"
    assert study.main([str(tiny), "--out", str(a_file), "--quiet"]) == 2
    assert "is a file" in _one_error_line(capsys)
    assert report.main([str(tmp_path), "--out", str(a_file)]) == 2  # (no runs: the --out check comes first)
    assert "a_file" in _one_error_line(capsys)
    assert export.main([str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "is a folder" in _one_error_line(capsys)
    assert render.main([str(tmp_path), "--png", str(tmp_path)]) == 2
    assert "is a folder" in _one_error_line(capsys)
    assert render.main([str(tmp_path), "--png", str(tmp_path / "x.png"), "--still-time", "-1"]) == 2  # was frames[-20]
    assert "--still-time -1.0: allowed [0, 600] s" in _one_error_line(capsys)


# ---- 4. --resume with the stored config; never a new run ---------------------------------------------


@pytest.fixture
def seed4_run(tmp_path):
    out = tmp_path / "o"
    assert main(["--env", "hills", "--budget", "2", "--seed", "4", "--generations", "1", "--population", "6", "--offspring", "4",
                 "--duration", "1", "--out", str(out), *FAST]) == 0
    return out


def test_resume_alone_continues_with_the_stored_config(seed4_run, capsys):
    """Catches: --resume needing every flag repeated, and `--resume --out DIR` starting a new
    run (c1-s0 with the defaults) next to the stored c1-s4."""
    before = _stored(seed4_run / "c1-s4")
    capsys.readouterr()
    assert main(["--resume", "--out", str(seed4_run), "--generations", "2", "--backend", "mujoco", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert f"resuming {seed4_run / 'c1-s4'} from generation 2" in err
    assert sorted(p.name for p in seed4_run.iterdir()) == ["c1-s4"]
    assert len(_stats(seed4_run / "c1-s4")) == 3
    after = _stored(seed4_run / "c1-s4")
    assert R.config_differences(before, after) == []  # same config (generations may grow)


def test_resume_lists_every_contradicting_flag_at_once(seed4_run, capsys):
    """Catches: one difference named per try (three tries to resume the quick start)."""
    assert main(["--resume", "--out", str(seed4_run), "--env", "flat", "--budget", "5", "--duration", "30", "--quiet"]) == 2
    line = _one_error_line(capsys)
    for piece in ("terrain.name: stored 'hills', asked 'flat'", "learn.budget: stored 2, asked 5", "control.duration: stored 1.0, asked 30.0", "different config"):
        assert piece in line, line
    assert len(_stats(seed4_run / "c1-s4")) == 2


def test_resume_never_starts_a_run(seed4_run, tmp_path, capsys):
    """Catches: --resume silently starting runs that the folder does not hold."""
    assert main(["--resume", "--out", str(seed4_run), "--seed", "0", "--quiet"]) == 2
    assert "holds no run c1-s0" in _one_error_line(capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    for out in (empty, tmp_path / "absent"):
        assert main(["--resume", "--out", str(out), "--quiet"]) == 2
        assert "nothing to resume" in _one_error_line(capsys)
    assert sorted(p.name for p in seed4_run.iterdir()) == ["c1-s4"] and list(empty.iterdir()) == [] and not (tmp_path / "absent").exists()


# ---- 5. progress inside a generation, ETA from recent generations ------------------------------------


def test_progress_inside_a_generation(tmp_path, monkeypatch, capsys):
    """Catches: a generation that prints nothing until it ends (the paper's generation 0 was
    silent for 80 s)."""
    monkeypatch.setattr(R.progress, "PROGRESS_EVERY_S", 0.0)  # where Progress reads it
    assert main(["--budget", "3", "--generations", "1", "--population", "6", "--offspring", "4", "--duration", "1",
                 "--out", str(tmp_path / "o"), "--backend", "mujoco", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    inside = [int(k) for k in re.findall(r"gen 0/1: (\d+)/18 evaluations", err)]  # 6 bodies x B=3; chunks of 4 bodies
    assert inside == [4, 8, 12, 14, 16, 18], err
    assert "gen 0/1: 18/18 evaluations (100%)" in err and "gen 1/1: 12/12 evaluations (100%)" in err
    assert err.index("gen 0/1: 4/18") < err.index("gen 0/1 |")  # inside the generation, before its line


def test_eta_comes_from_recent_generations(capsys):
    """Catches: ETA = elapsed / generations done x remaining (generation 0, five times the
    bodies plus the compiles, made it 2-5x too long: 11 h that fell to 2 h)."""
    now = [0.0]
    p = R.Progress("x", 495, quiet=False, bodies_per_generation=10, clock=lambda: now[0])
    for g, wall, bodies in [(0, 80.0, 50), (1, 15.0, 10), (2, 15.0, 10), (3, 15.0, 10)]:
        p.start_generation(g, bodies * 30)
        now[0] += wall
        p.update(g, 0, 0.0, 0.0, 1.0, wall, bodies)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.endswith(f"ETA {R._hms(15.0 * (495 - 3))}"), last  # 2h03m00s, not (80 + 45) / 4 x 492 = 4h16m


# ---- 6. kill -9: pool workers exit quietly ----------------------------------------------------------


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(d))
    return out


def _alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill9_mid_generation_leaves_no_tracebacks(tmp_path):
    """Catches: orphaned spawn-pool workers printing BrokenPipeError tracebacks (and the
    resource tracker its leaked-semaphore warning) after a kill -9 of the main process."""
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "mjxevo.run", "--budget", "1", "--generations", "2", "--population", "40",
                                 "--offspring", "4", "--duration", "10", "--backend", "mujoco", "--workers", "2", "--quiet",
                                 "--out", str(tmp_path / "o")], cwd=ROOT, stdout=err, stderr=err)
        deadline = time.time() + 120
        while len(_children(proc.pid)) < 3 and proc.poll() is None and time.time() < deadline:  # 2 workers + resource tracker
            time.sleep(0.05)
        time.sleep(1.0)  # the workers are mid-rollout (40 bodies x 10 s take several seconds)
        kids = _children(proc.pid)
        assert proc.poll() is None and len(kids) >= 3, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 20
        while any(_alive(k) for k in kids) and time.time() < deadline:
            time.sleep(0.05)
        assert not any(_alive(k) for k in kids), "workers outlived their parent"
        time.sleep(0.5)
    text = err_path.read_text()
    assert "Traceback" not in text and "Error" not in text and "leaked" not in text, text[-2000:]


# ---- 7. the end of a run ------------------------------------------------------------------------------


def test_end_of_run_names_best_fitness_database_and_next_steps(tmp_path, capsys):
    """Catches: a last line with the database path only (no best fitness in m, no hint of
    mjxevo.report / mjxevo.render)."""
    out = tmp_path / "o"
    assert main(["--budget", "1", "--seeds", "0-1", "--generations", "1", "--population", "6", "--offspring", "4", "--duration", "1",
                 "--out", str(out), "--backend", "mujoco", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    best = {}
    for name in ("c1-s0", "c1-s1"):
        with RunDatabase(out / name / "run.sqlite") as db:
            best[name] = db.conn.execute("SELECT MAX(fitness) FROM individuals").fetchone()[0]
        assert f"{name}: 2 generations" in err and f"best body walked {best[name]:.3f} m" in err
        assert f"database: {out / name / 'run.sqlite'}" in err
    top = max(best, key=best.get)
    assert f"python -m mjxevo.report {out}" in err and f"python -m mjxevo.render {out / top} --best" in err


# ---- 11. smaller things ---------------------------------------------------------------------------------


def test_seeds_reversed_range(tmp_path, capsys):
    """Catches: '5-2' read as an empty range ("expected distinct integers")."""
    assert main(["--seeds", "5-2", "--out", str(tmp_path / "o")]) == 2
    assert "--seeds '5-2': the range 5-2 is reversed; write 2-5" in _one_error_line(capsys)


def test_every_physics_preset_in_help_and_readme(capsys):
    """Catches: the README flag table (or --help) listing only some presets."""
    with pytest.raises(SystemExit):
        main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    row = next(line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| `--physics`"))
    for name in C.PHYSICS_PRESETS:
        assert f"`{name}`" in row, name
        assert f"{name} (" in help_text, name


def test_a_setting_added_since_a_run_was_stored_reads_as_its_default():
    """A run stored before a setting existed resumes when the setting is at its default (off),
    and not when it is asked on (physics.contact_timeconst, added with issue 21's candidates)."""
    stored = {"physics": {"name": "euler", "timestep": 0.005}}
    assert R.config_differences(stored, {"physics": {"name": "euler", "timestep": 0.005, "contact_timeconst": 0.0}}) == []
    assert R.config_differences(stored, {"physics": {"name": "euler", "timestep": 0.005, "contact_timeconst": 0.04}}) == [
        "physics.contact_timeconst: stored None, asked 0.04"]
