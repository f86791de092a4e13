"""A study's physics audits, for the report: each run's stored audit, or one computed now
(and cached) for a run that has none, their means per experiment, and the report's section.

The audit itself (what is simulated again, its metrics, the audit at the end of a run) is
mjxevo.audit; this module only reads run databases and calls it.
"""

from __future__ import annotations

import json
import math
import sqlite3
import sys
from pathlib import Path

import numpy as np

from mjxevo.analysis.data import connect_ro
from mjxevo.audit import (
    PERTURBATION,
    REPRODUCE_ABS,
    REPRODUCE_REL,
    TOP,
    final_elites,
    last_generation,
    load,
    metrics,
    number_text,
    percent_text,
    physics_of,
    run_audits,
)


def _cache_key(conn: sqlite3.Connection, generation: int, top: int) -> str:
    """What an audit computed by the report depends on: the elites (ids, stored fitness)."""
    _, elites = final_elites(conn, top)
    return json.dumps([generation, [(e.individual_id, e.stored) for e in elites]])


def study_audit(runs: list, mode: str = "on", workers: int | None = None, cache: Path | None = None, quiet: bool = True) -> dict:
    """Every run's audit (`mjxevo.analysis.RunData` with at least one generation): the stored
    one of its last complete generation where there is one; else, unless the run's config
    says ``audit = "off"``, computed now for a finished run (one killed during its audit, or
    made before audits existed) and, with ``mode`` "all", for an unfinished one too (its
    current population: a study still running, or killed); kept in ``cache`` (a JSON file)
    so that the next report does not simulate it again.  ``mode`` "off": stored audits only.
    The databases are only read.

    Returns {"enabled", "runs": [per run: name, experiment, source, generation, metrics,
    settings], "experiments": [per (env, budget, controllers): means over its runs],
    "computed_cpu_s": CPU s the report spent simulating}."""
    cached = {}
    if cache is not None and Path(cache).exists():
        try:
            cached = json.loads(Path(cache).read_text())
        except (OSError, json.JSONDecodeError):
            cached = {}
    entries, compute = [], []
    conns = []
    try:
        for r in runs:
            conn = connect_ro(r.path / "run.sqlite")
            conns.append(conn)
            entry = {"run": r.name, "env": r.env, "budget": r.budget, "controllers": r.controllers, "seed": r.seed,
                     "generation": last_generation(conn)}
            stored = load(conn)
            if stored is not None:
                entry.update(source="stored at the end of the run", rows=stored["rows"], settings=stored["settings"])
            elif r.config.get("audit", "on") == "off":
                entry.update(source="off in the run's config")
            elif mode == "off":
                entry.update(source="not computed (report --audit off)")
            elif not r.complete and mode != "all":
                entry.update(source="not yet (unfinished: audited at its end; report --audit all audits its current population)")
            elif (why := _unauditable(r.config)) is not None:
                entry.update(source=f"not auditable ({why})")
            else:
                key = _cache_key(conn, entry["generation"], TOP)
                hit = cached.get(r.name)
                if hit is not None and hit.get("key") == key:
                    entry.update(source="computed by a report (cached)", rows=hit["rows"], settings=hit["settings"])
                else:
                    entry.update(source="computed by this report", key=key)
                    compute.append((entry, r.config, conn))
            entries.append(entry)
        if compute:
            if not quiet:
                print(f"[report] auditing {len(compute)} runs without a stored audit (their final top {TOP}, 3 MuJoCo C simulations "
                      "each; --audit off skips it) ...", file=sys.stderr, flush=True)
            results = run_audits([(cfg, conn) for _, cfg, conn in compute], workers=workers)
            for (entry, _, _), a in zip(compute, results):
                if a is None:
                    entry.update(source="no population to audit")
                    continue
                entry.update(rows=a.rows(), settings=a.settings)
                cached[entry["run"]] = {"key": entry.pop("key"), "rows": entry["rows"], "settings": a.settings}
            if cache is not None:
                Path(cache).write_text(json.dumps(cached))
    finally:
        for conn in conns:
            conn.close()
    computed = 0.0
    for e in entries:
        e.pop("key", None)
        if "rows" in e:
            e["metrics"] = metrics(e["rows"])
            if e["source"] == "computed by this report":
                computed += e["metrics"]["reference_cpu_s"] + e["metrics"]["own_cpu_s"]
    evaluations = {r.name: float(r.gens["evaluations"][-1]) for r in runs if len(r.gens.get("evaluations", ()))}
    return {"mode": mode, "top": TOP, "perturbation_m": PERTURBATION, "runs": entries,
            "experiments": _by_experiment(entries, evaluations), "computed_cpu_s": computed}


def _unauditable(config: dict) -> str | None:
    """Why a stored config cannot be simulated again here (None: it can), e.g. an old one."""
    try:
        physics_of(config)
    except (KeyError, TypeError, ValueError) as e:
        return f"{type(e).__name__}: {e}".splitlines()[0]
    return None


def _by_experiment(entries: list[dict], evaluations: dict) -> list[dict]:
    """Per (env, budget, controllers): the mean over its audited runs of what the elites keep
    and how their ranks agree; the elites not reproduced; the reference's CPU s; and the audit's
    CPU s against an estimate of the runs' own (their evaluations x the own preset's CPU s per
    evaluation, as measured on the elites)."""
    groups: dict[tuple, list[dict]] = {}
    for e in entries:
        groups.setdefault((e["env"], e["budget"], e["controllers"]), []).append(e)
    out = []
    for (env, budget, controllers), es in sorted(groups.items()):
        done = [e for e in es if "metrics" in e]
        row = {"env": env, "budget": budget, "controllers": controllers, "runs": len(es), "audited": len(done),
               "sources": sorted({e["source"] for e in es})}
        if done:
            ms = [e["metrics"] for e in done]

            def mean(k):
                v = np.array([m[k] for m in ms], dtype=float)
                v = v[np.isfinite(v)]
                return float(v.mean()) if len(v) else float("nan")

            run_cpu = [evaluations.get(e["run"], 0.0) * e["metrics"]["own_cpu_s_per_eval"] for e in done]
            audit_cpu = sum(m["reference_cpu_s"] + m["own_cpu_s"] for m in ms)
            row.update({k: mean(k) for k in ("top_mean_stored", "top_mean_reference", "kept_reference_mean", "kept_reference_median",
                                             "rho_reference", "kept_own_perturbed_mean", "kept_own_perturbed_median", "rho_own_perturbed",
                                             "reference_cpu_s_per_eval", "own_cpu_s_per_eval")})
            row.update(elites=int(sum(m["elites"] for m in ms)),
                       not_reproduced=[{"run": e["run"], "individual_ids": e["metrics"]["not_reproduced"]} for e in done if e["metrics"]["not_reproduced"]],
                       reference_cpu_s=float(sum(m["reference_cpu_s"] for m in ms)), audit_cpu_s=float(audit_cpu),
                       audit_share_of_run_cpu=float(audit_cpu / sum(run_cpu)) if sum(run_cpu) > 0 else float("nan"),
                       own_presets=sorted({e["settings"]["own_physics"]["name"] for e in done}))
        out.append(row)
    return out


def markdown(audit: dict) -> list[str]:
    """The report's section on the audit (lines)."""
    L = ["", "## Physics audit: did the run's physics tell the truth?", "",
         f"At the end of each run its final population's top {audit['top']} (by stored fitness, with their learned controllers) are "
         "simulated again by MuJoCo C: under the `reference` preset (the authors' physics, 1 ms RK4), under the run's own preset "
         f"with the spawn moved {audit['perturbation_m']:g} m, and under the run's own preset as evolved (a replay, "
         "which must give the stored fitness). \"Kept\": fitness under the other physics over the stored fitness (ratio of the "
         "means; median of the per-elite ratios). Spearman: rank agreement of the elites' stored fitness with the other physics. "
         "Figures are means over the experiment's audited runs. Audit CPU share: the audit's CPU s over the runs' evaluations "
         "times the own preset's CPU s per evaluation measured on the elites (an estimate of the runs' own CPU time).", ""]
    if not audit["runs"]:
        return L + ["No run to audit."]
    L += ["| terrain | B | C | runs audited | own preset | top mean stored -> reference (m) | kept under reference (mean / median) "
          "| Spearman (stored, reference) | kept under own +1e-6 m (mean / median) | Spearman (stored, own +1e-6 m) | not reproduced "
          "| reference CPU s (per evaluation) | audit CPU share of the runs |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for x in audit["experiments"]:
        if not x["audited"]:
            L.append(f"| {x['env']} | {x['budget']} | {x['controllers']} | 0 of {x['runs']} ({'; '.join(x['sources'])}) | | | | | | | | | |")
            continue
        bad = sum(len(n["individual_ids"]) for n in x["not_reproduced"])
        L.append(f"| {x['env']} | {x['budget']} | {x['controllers']} | {x['audited']} of {x['runs']} | {', '.join(x['own_presets'])} "
                 f"| {x['top_mean_stored']:.3f} -> {x['top_mean_reference']:.3f} | {percent_text(x['kept_reference_mean'])} / {percent_text(x['kept_reference_median'])} "
                 f"| {number_text(x['rho_reference'])} | {percent_text(x['kept_own_perturbed_mean'])} / {percent_text(x['kept_own_perturbed_median'])} "
                 f"| {number_text(x['rho_own_perturbed'])} | {bad} of {x['elites']} | {x['reference_cpu_s']:.1f} ({x['reference_cpu_s_per_eval']:.3f}) "
                 f"| {_share(x['audit_share_of_run_cpu'])} |")
    flagged = [(x, n) for x in audit["experiments"] if x["audited"] for n in x["not_reproduced"]]
    if flagged:
        L += ["", "**Stored fitness not reproduced** under the run's own physics (replay further than "
              f"{REPRODUCE_ABS * 1e3:g} mm + {REPRODUCE_REL * 100:g} % from the stored value: a bug, another MuJoCo version or machine, "
              "or a GPU backend that differs from MuJoCo C): "
              + "; ".join(f"{n['run']} individuals {', '.join(map(str, n['individual_ids']))}" for _, n in flagged)]
    sources = sorted({e["source"] for e in audit["runs"]})
    L += ["", "Audits: " + "; ".join(f"{sum(e['source'] == s for e in audit['runs'])} runs {s}" for s in sources)
          + (f" ({audit['computed_cpu_s']:.1f} CPU s)" if audit["computed_cpu_s"] else "") + "."]
    return L


def _share(v: float) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{100 * v:.0f} %" if v >= 0.1 else f"{100 * v:.2g} %"
