"""python -m mjxevo.study STUDY.toml --out DIR: run every run of a study.

    python -m mjxevo.study experiments/paper.toml --out study/ --dry-run
    python -m mjxevo.study experiments/smoke.toml --out study-smoke/
    python -m mjxevo.study experiments/paper.toml --out /shared/study --ray-address auto

Study file format (TOML)
------------------------
Top level: any key or table that ``python -m mjxevo.run --config`` reads (``population``,
``offspring``, ``generations``, ``duration``, ``hill_height``, ``backend``, ``physics``,
``learner``, ``[body]``, ``[terrain]``, ``[learn]``, ``[evolve]``, ``[control]``,
``[fitness]`` ...), shared by every experiment, plus the study keys

    name = "paper"                 # optional, for reports
    description = "..."            # optional
    envs = ["flat", "hills"]       # terrains      (default ["flat"])
    budgets = [1, 30, 50]          # learning budgets (default [30])
    controllers = [1, 4, 8]        # controller counts (default [1])
    seeds = "0-4"                  # repetitions: "0-4", "0,2,5" or [0, 1] (default "0")

and an optional array of ``[[experiment]]`` tables.  Each one takes the same keys (its
tables are merged key by key over the top-level ones) and one more, ``label``: a prefix of
its group folders.  Without ``[[experiment]]`` the top level is the only experiment.
Every experiment expands into one *group* per (env, budget) of runs (its controllers x
seeds).

Schedules (``--schedule``)
--------------------------
``stream`` (default): every unfinished run of the study in flight in one process
(``mjxevo.stream``); each step evaluates every run's pending evaluations, whatever its
budget, terrain or controller count, in one batched rollout.  A run's results are those
it has alone (``python -m mjxevo.run`` with its seed; with MuJoCo C row for row).
``groups``: one group after another, the runs of a group in lockstep
(``mjxevo.run.group.run_group``), as before the stream; kept for comparison.

Output: ``DIR/<label><env>-b<budget>/c<C>-s<seed>/run.sqlite`` (and ``checkpoint/``) and
``DIR/<group>/group.toml``: the group's settings as a ``--config`` file, so that
``python -m mjxevo.run --config DIR/<group>/group.toml --out DIR/<group> --resume`` continues
a group by hand.  ``DIR/study.toml`` is a copy of the study file.

At the end, every finished run audits its physics (`mjxevo.audit`: its final top 10 under
``reference``, under its own preset with the spawn moved 1e-6 m, and replayed), on the
stream's MuJoCo C pool; ``--audit off`` (or ``audit = "off"`` in the file) skips it.

Running again (or with ``--resume``, which also insists that DIR holds a study) skips
finished runs (a database with every generation) and resumes interrupted ones from their
last complete generation, on the MuJoCo versions they were started with (stored in each
database; other ones are refused: exit 2).  ``--ray-address`` splits the unfinished runs
into one stream per GPU of the cluster (``num_gpus=1`` each; on a CPU cluster one per ``--cpus-per-group``
CPUs), or with ``--schedule groups`` runs one Ray task per group; DIR must then be on a
file system that every Ray node sees.
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np

from mjxevo.audit import MODES
from mjxevo.audit import owed as audit_owed
from mjxevo.rescore import owed as rescore_owed
from mjxevo.run.config import UsageError
from mjxevo.run.group import run_group
from mjxevo.run.state import StoredRun, check_versions, make_folder, stored_run
from mjxevo.stream import run_stream
from mjxevo.study_plan import Group, load_study, plan_study, to_toml

EXIT_USAGE = 2



SCHEDULES = ("stream", "groups")
PAPER_STUDY = Path(__file__).resolve().parents[1] / "experiments" / "paper.toml"  # in a clone of the repository
# The steady step of a study's stream on the card, by bodies per step: what the dry run's
# projection multiplies a study's chain by.  MuJoCo Warp 4.2 (bundled in mujoco-mjx 4.2) on one
# H100 with the default gpu_determinism "on", bench/bench_gpu_step.py's steady steps 3-4 (the
# slower taken), 2026-12-25 (bench/gpu/step-on-h100-2026-12-25-mjw42.json): 900 = paper.toml's 90
# runs x 10 offspring (bench/paper-steady.toml), 1,800 = paper10.toml's 180 runs
# (bench/paper10-steady.toml).  With gpu_determinism "off" the 900-body step is 3.50-3.58 s.  A
# width not measured is projected at the widest measured one below it, as a lower bound ("at least").
STEADY_STEP_S: dict[int, tuple[float, str]] = {
    900: (4.33, "MuJoCo Warp 4.2 on one H100, gpu_determinism on, bench_gpu_step 2026-12-25"),
    1800: (6.22, "MuJoCo Warp 4.2 on one H100, gpu_determinism on, bench_gpu_step 2026-12-25"),
}


class GroupsFailed(Exception):
    """Some Ray tasks (groups or streams) failed (the others finished); exit status 1."""




# ---- state of runs on disk ------------------------------------------------------------------------


def completed_generations(db_path: Path) -> int:
    """Number of committed generations in a run database (0 when absent or unreadable)."""
    if not db_path.exists():
        return 0
    try:
        conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
        try:
            row = conn.execute("SELECT MAX(generation) FROM generations").fetchone()
        finally:
            conn.close()
    except sqlite3.Error:
        return 0
    return 0 if row[0] is None else int(row[0]) + 1


def run_status(out: Path, group: Group, cfg) -> str:
    """'done' (every generation committed and nothing owed: its audit stored, where it has one),
    'partial' or 'new'."""
    folder = out / group.name / cfg.name
    done = completed_generations(folder / "run.sqlite")
    if done >= cfg.generations + 1 and not _owes(folder / "run.sqlite", cfg):
        return "done"
    return "partial" if folder.exists() else "new"


def _owes(db_path: Path, cfg) -> bool:
    """Whether a run with every generation committed still owes work: its audit
    (`mjxevo.audit.owed`) or re-scored members (`mjxevo.rescore.owed`)."""
    try:
        conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
        try:
            mode = getattr(cfg, "audit", "on")
            return audit_owed(conn, mode) or rescore_owed(conn, mode)
        finally:
            conn.close()
    except sqlite3.Error:
        return True


def _stored(folder: Path):
    """A run's stored config and versions; an unreadable database as one with none (RunState
    gives its error when it opens it)."""
    try:
        return stored_run(folder)
    except UsageError:
        return StoredRun(folder, None, 0)


def _run_one_group(group_name: str, runs: list, out: str, workers: int | None, quiet: bool) -> dict:
    """Run (or resume) the unfinished runs of one group; returns a summary.  Also the Ray task."""
    t0 = time.perf_counter()
    states = run_group(runs, Path(out) / group_name, resume=True, workers=workers, quiet=quiet)
    return {
        "group": group_name,
        "runs": [s.cfg.name for s in states],
        "generations": [s.next_generation for s in states],
        "wall_s": time.perf_counter() - t0,
    }


def _run_one_stream(label: str, entries: list, out: str, workers: int | None, quiet: bool) -> dict:
    """Run (or resume) runs of several groups in one stream; ``entries`` are (group name,
    RunConfig).  Also the Ray task of a stream."""
    t0 = time.perf_counter()
    states = run_stream([(cfg, Path(out) / group / cfg.name) for group, cfg in entries], resume=True, workers=workers, quiet=quiet,
                        calibration_dir=Path(out))
    return {
        "stream": label,
        "runs": [f"{group}/{s.cfg.name}" for (group, _), s in zip(entries, states)],
        "generations": [s.next_generation for s in states],
        "wall_s": time.perf_counter() - t0,
    }


def split_runs(entries: list, parts: int) -> list[list]:
    """Deal runs to ``parts`` streams, largest first, each to the stream with the fewest
    evaluations so far (balanced load; every stream gets some of the longest runs)."""
    def evaluations(cfg) -> int:
        return cfg.learn.budget * (cfg.evolve.population + cfg.evolve.offspring * cfg.generations)

    streams: list[list] = [[] for _ in range(max(1, min(parts, len(entries))))]
    load = [0] * len(streams)
    for entry in sorted(entries, key=lambda e: -evaluations(e[1])):
        k = int(np.argmin(load))
        streams[k].append(entry)
        load[k] += evaluations(entry[1])
    order = {id(e): i for i, e in enumerate(entries)}
    return [sorted(s, key=lambda e: order[id(e)]) for s in streams]


def _prepare_out(out: Path, study_path: Path, groups: list[Group]) -> None:
    make_folder(out, "--out")
    target = out / "study.toml"
    if not target.exists() or target.read_bytes() != Path(study_path).read_bytes():
        shutil.copyfile(study_path, target)
    for g in groups:
        (out / g.name).mkdir(exist_ok=True)
        (out / g.name / "group.toml").write_text(
            f"# written by python -m mjxevo.study from {study_path}; runs: controllers x seeds below\n"
            + to_toml({**g.settings, "controllers": sorted({c.control.n_controllers for c in g.runs}),
                       "seeds": sorted({c.seed for c in g.runs})})
        )


def describe(out: Path, groups: list[Group]) -> str:
    lines = []
    total = {"done": 0, "partial": 0, "new": 0}
    for g in groups:
        st = [(cfg.name, run_status(out, g, cfg)) for cfg in g.runs]
        for _, s in st:
            total[s] += 1
        first = g.runs[0]
        lines.append(
            f"{g.name}: env {g.env}, budget {g.budget}, {first.generations} generations, population {first.evolve.population}, "
            f"offspring {first.evolve.offspring}, {len(g.runs)} runs: " + " ".join(f"{n}({s})" for n, s in st)
        )
    lines.append(f"{len(groups)} groups, {sum(total.values())} runs: {total['done']} done, {total['partial']} partial, {total['new']} new")
    return "\n".join(lines)


def chain(groups: list[Group], out: Path | None = None) -> dict:
    """The stream's sequential chain: the most steps any unfinished run still needs (its
    generations one after another, each its learning's sequential steps; a generation's
    chunks run side by side), which runs have it, and the bodies per step while every
    unfinished run is in flight.  ``out`` None: every run from the start."""
    steps, longest, width = 0, [], 0
    for g in groups:
        for cfg in g.runs:
            done = 0 if out is None else completed_generations(out / g.name / cfg.name / "run.sqlite")
            left = max(0, cfg.generations + 1 - done) * cfg.learn.sequential_steps
            if left == 0:
                continue
            width += cfg.evolve.offspring
            if left > steps:
                steps, longest = left, []
            if left == steps and g.name not in longest:
                longest.append(g.name)
    return {"steps": steps, "groups": longest, "bodies_per_step": width}


def projected_hours(c: dict) -> tuple[float | None, str]:
    """(hours, how): the chain times the steady step measured at its width (`STEADY_STEP_S`),
    or at the widest measured width below it (a lower bound, said so); None without one."""
    widths = [w for w in sorted(STEADY_STEP_S) if w <= c["bodies_per_step"]]
    if not c["steps"] or not widths:
        return None, "no steady step measured at or below this width"
    seconds, where = STEADY_STEP_S[widths[-1]]
    exact = widths[-1] == c["bodies_per_step"]
    how = (f"{c['steps']:,} steps x {seconds:g} s, the steady step at {widths[-1]:,} bodies ({where})" if exact else
           f"at least {c['steps']:,} steps x {seconds:g} s, the steady step at {widths[-1]:,} bodies ({where}); "
           f"at {c['bodies_per_step']:,} not measured yet")
    return c["steps"] * seconds / 3600, how


def projection_lines(study_path: Path, groups: list[Group], out: Path) -> list[str]:
    """The dry run's chain and projected time on the card, and paper.toml's beside them."""
    c = chain(groups, out)
    hours, how = projected_hours(c)
    lines = [f"chain: {c['steps']:,} sequential steps ({', '.join(c['groups']) or 'nothing left'}); "
             f"{c['bodies_per_step']:,} bodies per step while every unfinished run is in flight",
             "projected on the card: " + (f"{'>= ' if how.startswith('at least') else ''}{hours:.1f} h ({how}; the first generations' wider "
                                          "steps and the last runs' narrower ones are not counted: bench/bench_stream.py replays the schedule)"
                                          if hours is not None else how)]
    if PAPER_STUDY.exists() and Path(study_path).resolve() != PAPER_STUDY:
        p = chain(plan_study(load_study(PAPER_STUDY), str(PAPER_STUDY)))
        p_hours, p_how = projected_hours(p)
        lines.append(f"paper.toml beside it (from the start): chain {p['steps']:,} steps, {p['bodies_per_step']:,} bodies per step, "
                     + (f"projected {'>= ' if p_how.startswith('at least') else ''}{p_hours:.1f} h" if p_hours is not None else p_how))
    return lines


def run_study(study_path: Path, out: Path, ray_address: str | None = None, cpus_per_group: int = 1,
              quiet: bool = False, dry_run: bool = False, schedule: str = "stream", resume: bool = False,
              audit: str | None = None) -> list[dict]:
    if schedule not in SCHEDULES:
        raise UsageError(f"--schedule {schedule!r}: allowed {', '.join(SCHEDULES)}")
    groups = plan_study(load_study(study_path), str(study_path), _overrides(audit))
    if dry_run:
        print(describe(out, groups))
        if schedule == "stream":
            todo = [cfg for g in groups for cfg in g.runs if run_status(out, g, cfg) != "done"]
            print(f"schedule stream: {len(todo)} unfinished runs in one stream, {sum(c.evolve.offspring for c in todo)} bodies per step "
                  f"while all are in flight")
            for line in projection_lines(study_path, groups, out):
                print(line)
        return []
    if resume and not (out / "study.toml").exists():
        raise UsageError(f"--resume: {out} holds no study (no study.toml); run without --resume to start it")
    if ray_address is not None:
        _import_ray()  # Ray missing: one line, before the study folder is written
    todo = []
    for g in groups:
        pending = [cfg for cfg in g.runs if run_status(out, g, cfg) != "done"]
        if pending:
            todo.append((g, pending))
    if todo:  # the MuJoCo the runs to be opened were run with, before anything is written (RunState checks it again)
        opened = [(g, cfg) for g in groups for cfg in g.runs] if schedule == "stream" else [(g, cfg) for g, pending in todo for cfg in pending]
        check_versions([_stored(out / g.name / cfg.name) for g, cfg in opened if (out / g.name / cfg.name / "run.sqlite").exists()], quiet)
    _prepare_out(out, study_path, groups)
    for g in groups:
        if not any(t is g for t, _ in todo):
            how = "replayed from their databases in the stream" if schedule == "stream" and todo else "skipped"
            print(f"[study] {g.name}: all {len(g.runs)} runs finished, {how}", file=sys.stderr, flush=True)
    if schedule == "stream":
        if not todo:
            return []
        # Every run of the study, the finished ones too: a resumed stream replays the study's
        # schedule from its first step (`mjxevo.stream.Stream`, "Resume"), and which run starts
        # when depends on every run's steps; a finished run's generations are only replayed.
        entries = [(g.name, cfg) for g in groups for cfg in g.runs]
        workers = next((g.workers for g in groups if g.workers is not None), None)
        if ray_address is not None:
            return _run_streams_with_ray(entries, out, ray_address, cpus_per_group, quiet)
        print(f"[study] one stream: {len(entries)} runs of {len(groups)} groups in flight together", file=sys.stderr, flush=True)
        r = _run_one_stream("stream", entries, str(out), workers, quiet)
        print(f"[study] stream finished in {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
        return [r]
    if ray_address is None:
        results = []
        for i, (g, pending) in enumerate(todo):
            print(f"[study] group {i + 1}/{len(todo)} {g.name}: {len(pending)} runs ({', '.join(c.name for c in pending)})", file=sys.stderr, flush=True)
            r = _run_one_group(g.name, pending, str(out), g.workers, quiet)
            print(f"[study] {g.name} finished in {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
            results.append(r)
        return results
    return _run_with_ray(todo, out, ray_address, cpus_per_group, quiet)


def _import_ray():
    try:
        import ray  # optional, heavy (mjxevo[ray]): loaded late on purpose, only with --ray-address
    except ImportError:
        raise UsageError("--ray-address: Ray is not installed; pip install 'mjxevo[ray]' (or run without --ray-address)") from None
    return ray


def _connect_ray(address: str, quiet: bool) -> tuple:
    """(ray, cluster resources, GPUs in the cluster), connected to ``address``."""
    ray = _import_ray()
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=not quiet)
        except Exception as e:  # ConnectionError and friends
            raise UsageError(f"--ray-address {address}: cannot connect ({type(e).__name__}: {e})".splitlines()[0]) from None
    resources = ray.cluster_resources()
    return ray, resources, int(resources.get("GPU", 0))


def _task_options(gpus: int, cpus_per_group: int) -> dict:
    return {"num_gpus": 1, "num_cpus": 1} if gpus else {"num_cpus": cpus_per_group}


def _run_streams_with_ray(entries: list, out: Path, address: str, cpus_per_group: int, quiet: bool) -> list[dict]:
    """One stream per GPU of the cluster (CPU cluster: per ``cpus_per_group`` CPUs)."""
    ray, resources, gpus = _connect_ray(address, quiet)
    options = _task_options(gpus, cpus_per_group)
    parts = split_runs(entries, gpus or max(1, int(resources.get("CPU", 1)) // cpus_per_group))
    task = ray.remote(max_retries=2, **options)(_run_one_stream)  # a retried stream resumes its runs
    print(f"[study] Ray at {address}: {resources.get('CPU', 0):.0f} CPUs, {gpus} GPUs; {len(entries)} runs in "
          f"{len(parts)} streams with {options}", file=sys.stderr, flush=True)
    pending = {task.remote(f"stream {k + 1}", part, str(out.absolute()), None if gpus else cpus_per_group, True): f"stream {k + 1}"
               for k, part in enumerate(parts)}
    return _collect(ray, pending, "streams")


def _run_with_ray(todo, out: Path, address: str, cpus_per_group: int, quiet: bool) -> list[dict]:
    ray, resources, gpus = _connect_ray(address, quiet)
    options = _task_options(gpus, cpus_per_group)
    task = ray.remote(max_retries=2, **options)(_run_one_group)  # a retried group resumes from its last generation
    print(f"[study] Ray at {address}: {resources.get('CPU', 0):.0f} CPUs, {gpus} GPUs; {len(todo)} groups with {options}", file=sys.stderr, flush=True)
    pending = {task.remote(g.name, runs, str(out.absolute()), None if gpus else cpus_per_group, True): f"group {g.name}" for g, runs in todo}
    return _collect(ray, pending, "groups")


def _collect(ray, pending: dict, what: str) -> list[dict]:
    """Wait for the Ray tasks; a failed one is reported and the others go on."""
    total = len(pending)
    results, failed = [], []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        name = pending.pop(ready[0])
        try:
            r = ray.get(ready[0])
        except Exception as e:  # RayTaskError wrapping the group's exception: the other groups go on
            cause = getattr(e, "cause", None) or e
            failed.append(f"{name}: {type(cause).__name__}: {str(cause).strip().splitlines()[-1] if str(cause).strip() else ''}")
            print(f"[study] {name} FAILED ({failed[-1]})", file=sys.stderr, flush=True)
            continue
        results.append(r)
        print(f"[study] {name} finished in {r['wall_s']:.1f} s ({len(results) + len(failed)}/{total} {what})", file=sys.stderr, flush=True)
    if failed:
        raise GroupsFailed(failed)
    return results


def summary_lines(out: Path, groups: list[Group]) -> list[str]:
    """The study at its end: per group its runs, generations done and final fitness (the
    best of the runs' final best bodies, and the mean over runs of the final population
    mean), then the next commands."""
    from mjxevo.analysis import find_runs  # SciPy (via mjxevo.analysis, ~1 s): loaded late on purpose, only for the summary at the end

    rows = [f"{'group':<16} {'runs':>5} {'generations':>12} {'best final (m)':>15} {'mean final (m)':>20}"]
    best_run, best_fit = None, -np.inf
    for g in groups:
        runs = [r for r in find_runs(out / g.name) if r.done_generations > 0]
        if not runs:
            rows.append(f"{g.name:<16} {0:>5}/{len(g.runs):<3}")
            continue
        gens = sorted({r.done_generations - 1 for r in runs})
        best = [float(r.gens["best_fitness"][-1]) for r in runs]
        mean = np.array([float(r.gens["mean_fitness"][-1]) for r in runs])
        spread = f" ± {mean.std(ddof=1):.3f}" if len(mean) > 1 else ""
        rows.append(f"{g.name:<16} {len(runs):>5} {'-'.join(map(str, (gens[0], gens[-1])[: 1 + (len(gens) > 1)])):>12} "
                    f"{max(best):>15.3f} {f'{mean.mean():.3f}{spread}':>20}")
        i = int(np.argmax(best))
        if best[i] > best_fit:
            best_run, best_fit = out / g.name / runs[i].name, best[i]
    lines = [f"[study] summary of {out}: {len(groups)} groups, {sum(len(g.runs) for g in groups)} runs "
             "(generations: the last one completed; mean final: over runs, ± std)"] + ["  " + r for r in rows]
    if best_run is not None:
        lines.append(f"next: python -m mjxevo.report {out} --out {out / 'report'}    # figures, report.md, rank tests")
        lines.append(f"      python -m mjxevo.render {best_run} --best --out best.mp4 --png best.png    # the best body ({best_fit:.3f} m)")
    return lines


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mjxevo.study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", type=Path, help="study TOML file, e.g. experiments/paper.toml")
    p.add_argument("--out", type=Path, required=True, help="study folder (created; reused to resume)")
    p.add_argument("--dry-run", action="store_true", help="list the groups and runs (and what is done) without running")
    p.add_argument("--resume", action="store_true", help="continue the study in --out (finished runs are skipped, killed ones resume)")
    p.add_argument("--schedule", default="stream", help=f"{' or '.join(SCHEDULES)}: every run in one stream (default), or groups one after another")
    p.add_argument("--ray-address", help="split the runs into one stream per GPU (or one task per group with --schedule groups) on this cluster ('auto', 'ray://host:10001', 'local')")
    p.add_argument("--cpus-per-group", type=int, default=1, help="with Ray on a CPU cluster: CPUs (and worker processes) per stream or group (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--audit", help="on or off: at the end of every run, re-score its final top 10 under the reference physics "
                   "and under its own with the spawn moved 1e-6 m (mjxevo.audit); overrides the study file's audit (default on)")
    return p


def _overrides(audit: str | None) -> dict:
    """Run keys the command line sets in every group."""
    if audit is None:
        return {}
    if audit not in MODES:
        raise UsageError(f"--audit {audit!r}: allowed {', '.join(MODES)}")
    return {"audit": audit}


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.cpus_per_group < 1:
            raise UsageError(f"--cpus-per-group {a.cpus_per_group}: must be >= 1")
        run_study(a.study, a.out, a.ray_address, a.cpus_per_group, a.quiet, a.dry_run, a.schedule, a.resume, a.audit)
        if not a.dry_run:
            for line in summary_lines(a.out, plan_study(load_study(a.study), str(a.study), _overrides(a.audit))):
                print(line, file=sys.stderr)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except GroupsFailed as e:
        for line in e.args[0]:
            print(f"error: {line}", file=sys.stderr)
        print("the other tasks finished; fix the cause and run the same command again to resume", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted: every completed generation is saved; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
