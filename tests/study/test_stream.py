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
    hold = tmp_path / "hold"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "w") as err:
        # Progress every 0.2 s instead of 10 s, so that a short study prints several lines;
        # while the file `hold` exists the stream waits before its next step, so that the
        # study cannot finish while this process writes a report (seconds on a loaded CPU).
        script = "\n".join([
            "import os, sys, time",
            "from mjxevo import stream, study",
            "stream.PROGRESS_INTERVAL = 0.2",
            "step = stream.Stream.step",
            "def held_step(self):",
            f"    while os.path.exists({str(hold)!r}):",
            "        time.sleep(0.02)",
            "    return step(self)",
            "stream.Stream.step = held_step",
            f"sys.exit(study.main([{str(MIXED)!r}, '--out', {str(out)!r}]))",
        ])
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
    slow = out / "hills-b3" / "c2-s0" / "run.sqlite"
    reports = []
    deadline = time.time() + 300
    while _gens(slow) < 2 and proc.poll() is None and time.time() < deadline:
        if _gens(out / "flat-b1" / "c1-s0" / "run.sqlite") and len(reports) < 2:
            hold.touch()  # the stream finishes its step and waits; its writer thread may still write
            res = report.write_report(out, tmp_path / f"report{len(reports)}")  # while the stream writes
            hold.unlink()
            reports.append((res["n_runs_found"], len(res["incomplete_runs"])))
        time.sleep(0.05)
    assert proc.poll() is None, "the study finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {n: _gens(out / n / "run.sqlite") for n in RUNS}
    assert 2 <= done["hills-b3/c2-s0"] < 9, done
    assert reports and all(found == 8 and incomplete >= 1 for found, incomplete in reports), reports
    lines = [l for l in log.read_text().splitlines() if l.startswith("[stream] runs")]
    pattern = (r"\[stream\] runs (\d+)/8 done, (\d+) in flight \| step [\d,]+ .* \| evals [\d,]+ \([\d,.]+/s\) \| device busy \d+ % since start"
               r"(, \d+ % over the last \S+)? \| elapsed \S+ \| ETA \S+( \| now: .*)?")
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


class _Run:
    def __init__(self, steps_left, generations_left=1, offspring=10, deferred=False, done=False):
        evolve = type("Evolve", (), {"offspring": offspring})()
        self.state = type("State", (), {"done": done, "cfg": type("Cfg", (), {"evolve": evolve})()})()
        self._steps, self._gens, self.deferred = steps_left, generations_left, deferred

    def remaining_steps(self):
        return self._steps

    def remaining_generations(self):
        return self._gens


def test_eta_replays_the_remaining_steps_at_their_measured_cost():
    """ETA = each remaining step at the cost measured for a step of its bodies (a line through
    the recent steps), the runs ending one after another.  Catches an ETA from the recent
    rate alone (it jumped 4x between lines on the GPU study: the steps of generation 0 hold
    4,500 bodies, later ones 900), one that ignores how a step's cost grows with its
    bodies, and one that forgets the extra step per generation of a run whose generations
    start beside the rollouts."""
    from mjxevo.stream import StreamProgress

    progress = StreamProgress(quiet=True)
    progress.start = 0.0
    progress.step_costs.extend([(900, 6.0), (300, 4.0), (600, 5.0)])  # 3 s + 1 s per 300 bodies
    stream = type("S", (), {"steps": 3, "evaluations": 1800, "last_rows": 600, "device_seconds": 9.0, "doing": lambda self: ""})()
    stream.runs = [_Run(100), _Run(50), _Run(0, 0, done=True)]  # 50 steps of 20 bodies, then 50 of 10
    expected = 50 * (3 + 20 / 300) + 50 * (3 + 10 / 300)
    assert progress.eta(stream) == pytest.approx(expected)
    line = progress.line(stream, 100.0)
    assert "runs 1/3 done, 2 in flight" in line and "device busy 9 %" in line and "ETA 5m0" in line, line
    # A run whose 10 generations start one step late: 10 more steps, its bodies spread over them.
    stream.runs = [_Run(100), _Run(50, 10, deferred=True)]
    expected = 60 * (3 + (10 + 10 * 50 / 60) / 300) + 40 * (3 + 10 / 300)
    assert progress.eta(stream) == pytest.approx(expected)


def test_a_long_step_still_prints_progress():
    """The ticker prints a line every interval while the main thread waits on a long step or
    sets the study up (the paper's first step of 4,500 bodies on 2 cores takes minutes).
    Catches progress printed only between steps."""
    import io
    from contextlib import redirect_stderr

    from mjxevo.stream import StreamProgress

    progress = StreamProgress(quiet=False, interval=0.2)
    err = io.StringIO()
    with redirect_stderr(err):
        progress.setup = "opening runs: 3/90"
        progress.start_ticker()
        time.sleep(1.0)  # the main thread busy elsewhere
        progress.stop()
    lines = [l for l in err.getvalue().splitlines() if l.startswith("[stream]")]
    assert len(lines) >= 3 and all("opening runs: 3/90" in l for l in lines), lines


def test_ray_split_deals_every_run_once_and_balances_the_load():
    """The runs of the paper's study over 4 streams (one per GPU): each run exactly once,
    in study order within a stream, evaluations per stream within 5 % of each other, and
    the 30 B=50 runs (the longest) spread over all streams.  Catches runs dropped or
    duplicated, and a split by position that puts whole groups on one GPU."""
    groups = study.plan_study(study.load_study(ROOT / "experiments" / "paper.toml"))
    entries = [(g.name, cfg) for g in groups for cfg in g.runs]
    parts = study.split_runs(entries, 4)
    assert len(parts) == 4 and sorted(id(e) for p in parts for e in p) == sorted(id(e) for e in entries)
    for p in parts:
        assert [entries.index(e) for e in p] == sorted(entries.index(e) for e in p)
    load = [sum(c.learn.budget * (50 + 10 * c.generations) for _, c in p) for p in parts]
    assert max(load) / min(load) < 1.05, load
    assert all(sum(c.learn.budget == 50 for _, c in p) >= 7 for p in parts)
    assert len(study.split_runs(entries[:3], 8)) == 3  # never an empty stream


def test_a_mixed_stream_on_mujoco_warp_shares_one_template(tmp_path):
    """The same mixed study (flat and box hills, budgets 1 and 3, controllers 1 and 2) on the
    warp backend (Warp's CPU device): every run completes, one backend serves both terrains
    (flat worlds carry the ridges parked), and the compiles stay within the bucket sizes of
    one template (at most 4 per template, never one per generation).  Catches a stream that
    cannot drive MuJoCo Warp, flat and hills worlds put into one template without parked
    ridges (their rows do not fit: an error), and programs rebuilt per step."""
    pytest.importorskip("warp")
    from mjxevo.sim.backends.warp_backend import compile_count

    toml = tmp_path / "mixed-warp.toml"
    toml.write_text(MIXED.read_text().replace('backend = "mujoco"', 'backend = "warp"').replace("generations = 8", "generations = 3"))
    before = compile_count()
    assert study.main([str(toml), "--out", str(tmp_path / "s"), "--quiet"]) == 0
    assert all(_gens(tmp_path / "s" / name / "run.sqlite") == 4 for name in RUNS)
    for name in (RUNS[0], RUNS[-1]):  # a flat and a hills run
        with RunDatabase(tmp_path / "s" / name / "run.sqlite") as d:
            assert {r["backend"] for r in d._rows("SELECT backend FROM individuals")} == {"warp"}
    assert 1 <= compile_count() - before <= 4


def test_learners_compute_while_the_host_commits_and_plans(tmp_path, monkeypatch):
    """A step sends every chunk its results but reads the next proposals off the device only
    when it submits them: the runs that finished meanwhile are committed and their next
    generations planned (the host work of a step) while the learners compute.  Logs when
    each proposal is made and first read, and when runs commit and plan.  Catches a stream
    (or learner) that reads each proposal as it makes it, which puts the whole learner on
    the host's critical path again."""
    from mjxevo import lifetime, stream as stream_module

    events: list[tuple[str, int]] = []
    made = lifetime.Proposal.__init__
    read = lifetime.Proposal.vectors
    planned = stream_module.plan_generation
    committed = stream_module.Stream._commit

    def init(self, x, n):
        made(self, x, n)
        events.append(("made", id(self)))

    def vectors(self):
        if self._vectors is None:
            events.append(("read", id(self)))
        return read(self)

    monkeypatch.setattr(lifetime.Proposal, "__init__", init)
    monkeypatch.setattr(lifetime.Proposal, "vectors", vectors)
    monkeypatch.setattr(stream_module, "plan_generation", lambda state: (events.append(("plan", 0)), planned(state))[1])
    monkeypatch.setattr(stream_module.Stream, "_commit", lambda self, r: (events.append(("commit", 0)), committed(self, r))[1])
    toml = tmp_path / "short.toml"
    toml.write_text(MIXED.read_text().replace("generations = 8", "generations = 2"))
    assert study.main([str(toml), "--out", str(tmp_path / "s"), "--quiet"]) == 0
    kinds = [k for k, _ in events]
    assert kinds.count("made") == kinds.count("read") > 0  # every proposal is read once
    overlapped = 0
    for i, (kind, pid) in enumerate(events):
        if kind == "made":
            j = events.index(("read", pid), i)
            overlapped += any(k in ("plan", "commit") for k, _ in events[i + 1:j])
    assert overlapped >= 10, overlapped
