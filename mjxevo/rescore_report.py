"""Figure 3 under the authors' physics, for the report: each run's population mean under
``reference`` at the generation figure 3 uses, from the re-score its run stored
(`mjxevo.rescore`), or re-scored here (and cached) where the run stored none of that
generation; and what the stored re-scores cost.

A run stores the re-score of its claims generation (100,000 evaluations) and of its last
one.  A study whose runs are short of 100,000 evaluations (a small or partial one) takes
figure 3 at the largest count every run reached, which for the longer runs is a generation
they did not re-score: the report does it, under the same rules as the physics audit
(`mjxevo.audit_report`): ``--audit on`` for finished runs, ``all`` for unfinished ones too,
``off`` none.  The databases are only read.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from mjxevo import rescore
from mjxevo.analysis.data import connect_ro
from mjxevo.audit import _settings_key, physics_of, run_jobs
from mjxevo.sim.backends.cpu import CpuPool


def _key(members: list) -> list:
    """What a re-score computed by the report depends on: the members (ids, stored fitness)."""
    return [[m.individual_id, m.stored] for m in members]


def _read_cache(path: Path | None) -> dict:
    if path is None or not Path(path).exists():
        return {}
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def reference_at(runs: list, at: dict, mode: str = "on", workers: int | None = None, cache: Path | None = None,
                 quiet: bool = True) -> dict:
    """Figure 3's values under ``reference``: ``at`` (`mjxevo.analysis.fitness_at_evaluations`)
    with each run's value replaced by the mean of its population's reference fitness at the
    same generation, where there is one.  ``runs``: the `RunData` behind ``at``.

    Returns ``at``'s shape ({target, effective, note, values: {env: {budget: [...]}}}) with,
    per value, ``run_mean`` (the run's own) and ``source``; plus ``missing`` (runs without a
    reference value, and why), ``why`` (one line on them, None when none) and
    ``computed_cpu_s`` (what the report simulated)."""
    by_name = {r.name: r for r in runs}
    cached = _read_cache(cache)
    values: dict = {}
    missing, compute = [], []
    conns = []
    try:
        for env, by_budget in at.get("values", {}).items():
            for budget, vals in by_budget.items():
                for v in vals:
                    r = by_name[v["run"]]
                    conn = connect_ro(r.path / "run.sqlite")
                    conns.append(conn)
                    entry = {**v, "run_mean": v["mean_fitness"], "mean_fitness": None}
                    stored = rescore.load(conn, v["generation"])
                    members = rescore.population(conn, v["generation"])
                    hit = cached.get(r.name)
                    if stored is not None and stored["complete"]:
                        entry.update(source="stored by the run", rows=stored["rows"])
                    elif hit is not None and hit.get("generation") == v["generation"] and hit.get("key") == _key(members):
                        entry.update(source="re-scored by a report (cached)", rows=hit["rows"])
                    elif r.config.get("audit", "on") == "off":
                        entry.update(source="off in the run's config (audit = off)")
                    elif mode == "off":
                        entry.update(source="not computed (report --audit off)")
                    elif not r.complete and mode != "all":
                        entry.update(source="not yet (unfinished: re-scored at its end; report --audit all re-scores it now)")
                    else:
                        entry.update(source="re-scored by this report")
                        have = {row["individual_id"]: row for row in (stored["rows"] if stored is not None else [])}
                        compute.append((entry, r, members, have))
                    values.setdefault(env, {}).setdefault(budget, []).append(entry)
        computed = _compute(compute, workers, quiet)
        for entry, r, members, _ in compute:
            cached[r.name] = {"generation": entry["generation"], "key": _key(members), "rows": entry["rows"]}
        if compute and cache is not None:
            Path(cache).write_text(json.dumps(cached))
    finally:
        for conn in conns:
            conn.close()
    for env, by_budget in values.items():
        for budget, vals in by_budget.items():
            for e in vals:
                rows = e.pop("rows", None)
                ref = np.array([row["reference"] for row in rows], dtype=float) if rows else np.zeros(0)
                if rows and np.isfinite(ref).all():
                    e["mean_fitness"] = float(ref.mean())
                else:
                    if rows:
                        e["source"] += "; a non-finite reference fitness"
                    missing.append({"run": e["run"], "generation": e["generation"], "source": e["source"]})
            by_budget[budget] = [e for e in vals if e["mean_fitness"] is not None]
    why = None
    if missing:
        sources = sorted({m["source"] for m in missing})
        why = f"{len(missing)} runs without reference scores ({'; '.join(sources)})"
    return {"target": at.get("target"), "effective": at.get("effective"), "note": at.get("note"), "values": values,
            "missing": missing, "why": why, "computed_cpu_s": computed}


def _compute(items: list, workers: int | None, quiet: bool) -> float:
    """Re-score the members each item lacks, one MuJoCo C pool per simulation settings; sets
    each entry's ``rows`` (position order).  Returns the CPU s spent."""
    if not items:
        return 0.0
    todo = [(i, m) for i, (_, _, members, have) in enumerate(items) for m in members if m.individual_id not in have]
    if not quiet:
        print(f"[report] re-scoring {len(todo)} population members of {len(items)} runs under reference for figure 3 "
              "(no stored re-score of the generation figure 3 uses; --audit off skips it) ...", file=sys.stderr, flush=True)
    phys = [physics_of(r.config) for _, r, _, _ in items]
    by_key: dict = {}
    for i, m in todo:
        p = phys[i]
        by_key.setdefault(_settings_key(p.control, p.fitness, p.body.geometry.joint_range), []).append((i, m))
    results: dict = {}
    spent = 0.0
    for members in by_key.values():
        p = phys[members[0][0]]
        pool = CpuPool(p.control, p.fitness, p.body.geometry.joint_range, workers)
        try:
            fitness, cpu_s = run_jobs(pool, [rescore.reference_job(phys[i], m) for i, m in members])
        finally:
            pool.close()
        spent += float(cpu_s.sum())
        for (i, m), f, s in zip(members, fitness, cpu_s):
            results[(i, m.individual_id)] = rescore.row(m, (f, False, s))
    for i, (entry, _, members, have) in enumerate(items):
        entry["rows"] = [have.get(m.individual_id) or results[(i, m.individual_id)] for m in members]
    return spent


def cost(runs: list) -> dict:
    """What the runs' stored re-scores cost: CPU s per run (all its re-scored generations) and
    per reference evaluation, over the runs with a complete stored re-score."""
    per_run, per_eval, members = [], [], 0
    for r in runs:
        conn = connect_ro(r.path / "run.sqlite")
        try:
            if not rescore.has_tables(conn):
                continue
            heads = conn.execute("SELECT generation, members FROM rescore_runs").fetchall()
            rows = conn.execute("SELECT generation, reference_cpu_s FROM rescore").fetchall()
        finally:
            conn.close()
        counts = {g: 0 for g, _ in heads}
        for g, _ in rows:
            counts[g] = counts.get(g, 0) + 1
        if not heads or any(counts.get(g, 0) != n for g, n in heads):
            continue
        cpu = np.array([s for _, s in rows], dtype=float)
        per_run.append(float(cpu.sum()))
        per_eval += list(cpu)
        members += len(cpu)
    return {"runs": len(per_run), "members": members,
            "cpu_s_per_run": float(np.mean(per_run)) if per_run else float("nan"),
            "cpu_s_total": float(np.sum(per_run)) if per_run else 0.0,
            "cpu_s_per_evaluation": float(np.mean(per_eval)) if per_eval else float("nan")}
