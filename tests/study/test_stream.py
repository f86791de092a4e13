"""One stream for a whole study (mjxevo.stream): the same databases as each run alone, an
exact resume after kill -9, progress and reports while it runs, and its pure pieces."""

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjxevo import report, run, study
from mjxevo.store import RunDatabase

ROOT = Path(__file__).resolve().parents[2]
MIXED = Path(__file__).with_name("mixed.toml")
RUNS = [f"{env}-b{b}/c{c}-s0" for env in ("flat", "hills") for b in (1, 3) for c in (1, 2)]


def _gens(db: Path) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
            return c.execute("SELECT COUNT(*) FROM generations").fetchone()[0]
    except sqlite3.Error:
        return 0


def _dump(db: Path) -> dict:
    with RunDatabase(db) as d:
        return d.dump_deterministic()


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    out = tmp_path_factory.mktemp("stream") / "s"
    assert study.main([str(MIXED), "--out", str(out), "--quiet"]) == 0
    return out


def test_every_run_equals_the_run_alone(streamed, tmp_path):
    """Each run of the stream wrote, row for row, what `mjxevo.run` writes for it alone.

    Catches a run whose learning depends on the stream: a BO state shared by the chunks of
    several runs (the stream's width instead of the run's offspring: batched BO is not
    batch-size invariant), bodies simulated on another run's terrain, learning keys or EA
    numbers drawn from a stream-wide counter, outcomes handed to the wrong chunk."""
    assert sorted(str(p.relative_to(streamed).parent) for p in streamed.glob("*/*/run.sqlite")) == sorted(RUNS)
    for name in RUNS:
        group, folder = name.split("/")
        controllers = folder.split("-")[0][1:]
        alone = tmp_path / group
        argv = ["--config", str(streamed / group / "group.toml"), "--controllers", controllers, "--seeds", "0", "--out", str(alone), "--quiet"]
        assert run.main(argv) == 0
        a, b = _dump(streamed / name / "run.sqlite"), _dump(alone / folder / "run.sqlite")
        for table in a:
            assert a[table] == b[table], (name, table)
        assert len(a["generations"]) == 9


def test_kill9_resume_progress_and_report_while_running(streamed, tmp_path):
    """kill -9 of a running stream, then `mjxevo.study --resume`: the same databases as the
    uninterrupted stream.  Meanwhile its progress names runs done / in flight, evaluations
    per second and an ETA, and `mjxevo.report` reads the partial databases.

    Catches a resumed stream that restarts runs from generation 0 or from a generation
    whose checkpoint it never wrote, commits a generation before all of its chunks are
    learned, or a report that fails on databases being written."""
    out = tmp_path / "killed"
    log = tmp_path / "stderr.txt"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "w") as err:
        # Progress every 0.2 s instead of 10 s, so that a short study prints several lines.
        script = ("import sys; from mjxevo import stream, study; stream.PROGRESS_INTERVAL = 0.2; "
                  f"sys.exit(study.main([{str(MIXED)!r}, '--out', {str(out)!r}]))")
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
    slow = out / "hills-b3" / "c2-s0" / "run.sqlite"
    reports = []
    deadline = time.time() + 300
    while _gens(slow) < 2 and proc.poll() is None and time.time() < deadline:
        if _gens(out / "flat-b1" / "c1-s0" / "run.sqlite") and len(reports) < 2:
            res = report.write_report(out, tmp_path / f"report{len(reports)}")  # while the stream writes
            reports.append((res["n_runs_found"], len(res["incomplete_runs"])))
        time.sleep(0.05)
    assert proc.poll() is None, "the study finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {n: _gens(out / n / "run.sqlite") for n in RUNS}
    assert 2 <= done["hills-b3/c2-s0"] < 9, done
    assert reports and all(found == 8 and incomplete >= 1 for found, incomplete in reports), reports
    lines = [l for l in log.read_text().splitlines() if l.startswith("[stream]")]
    pattern = r"\[stream\] runs (\d+)/8 done, (\d+) in flight \| step [\d,]+ .* \| evals [\d,]+ \([\d,.]+/s\) \| elapsed \S+ \| ETA \S+"
    assert lines and all(re.fullmatch(pattern, l) for l in lines), lines[-3:]
    assert study.main([str(MIXED), "--out", str(out), "--resume", "--quiet"]) == 0
    for name in RUNS:
        a, b = _dump(out / name / "run.sqlite"), _dump(streamed / name / "run.sqlite")
        for table in a:
            assert a[table] == b[table], (name, table)


def test_resume_needs_a_study_folder(tmp_path, capsys):
    assert study.main([str(MIXED), "--out", str(tmp_path / "none"), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --resume") and "\n" not in err
    assert study.main([str(MIXED), "--out", str(tmp_path / "none"), "--schedule", "random"]) == 2
    assert "--schedule 'random': allowed stream, groups" in capsys.readouterr().err
