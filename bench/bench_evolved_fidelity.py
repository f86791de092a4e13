"""Fidelity of physics presets on what evolution selects (issue 14), MuJoCo C.

For every candidate preset and terrain, several short evolutions with BO are run *under
that preset* (mjxevo.run, `--backend mujoco`), then every distinct individual (body +
learned controller) is re-scored with its learned controller under:

- ``reference`` (SPEC 6: 1 ms RK4, Newton 100 iterations),
- ``reference`` with the spawn height moved by 1e-6 m (the reference's own noise ceiling),
- the candidate with the spawn height moved by 1e-6 m (the candidate's own ceiling).

Per run: Spearman's rho(candidate, reference), rho(reference, reference+1e-6),
rho(candidate, candidate+1e-6); the top 10 by the candidate: mean fitness under both and
how much of it they keep under ``reference`` (median of the per-individual ratios, and the
ratio of the means), against what the reference's own top 10 keep under its perturbation.
The goal (issue 14, both terrains, on the mean over runs): rho(c, r) >= rho(r, r') - 0.03;
rho(c, c') >= rho(r, r') - 0.05; median kept >= 90 %; mean kept >= the reference's own - 10
points.  A cost phase then times each preset on the same evolved individuals, one process,
CPU seconds per 30-s evaluation (robust to a shared machine).

Ridges within reach (issue 21): ``--first-ridge 0.45`` moves the hills' first crest 0.45 m
ahead of the spawn (terrain label ``hills@0.45``; an --envs entry may also be such a label),
so that every limb starts next to a slope.  The table then also counts how many of each
run's top 10 end beyond the first crest (fitness > the crest's distance), under the preset
and under ``reference``: evidence that the ridges were used.

Results are checkpointed to the JSON after every run (``--group-seeds``: after every group of
runs; a killed bench loses at most that), and a rerun skips what the JSON holds: add seeds or
presets and run again.  ``--group-seeds`` evolves all seeds of a preset and terrain in one
lockstep group (mjxevo.run.run_group: their bodies share every batched rollout, so a
16-core pool is busy although one run has only 6 offspring).  ``--merge A.json B.json ...``
joins the JSONs of several calls (e.g. device calls split by preset) into --out and prints
one table, without simulating.

    python bench/bench_evolved_fidelity.py --presets fast,balanced --envs hills --seeds 1 --out /tmp/screen.json
    nice -n 10 python bench/bench_evolved_fidelity.py --presets fast,f5-conv,balanced --seeds 1-3 --workers 2
    python bench/bench_evolved_fidelity.py --envs hills --first-ridge 0.45 --presets euler,fast --seeds 1-5 --group-seeds --workers 16 --out ridge-a.json
    python bench/bench_evolved_fidelity.py --merge ridge-a.json ridge-b.json --out bench/ridge-fidelity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjxevo import config as C  # noqa: E402
from mjxevo.body.genotype import Body  # noqa: E402
from mjxevo.run import RunConfig, parse_int_list, run_group  # noqa: E402
from mjxevo.sim import MujocoBackend, SimSettings  # noqa: E402
from harness import write_json  # noqa: E402  (bench/ on the path)

PERTURBATION = 1e-6  # m added to the spawn clearance
TOP = 10
_REF = C.PHYSICS_PRESETS["reference"]
_FAST = C.PHYSICS_PRESETS["fast"]


def _p(name: str, base: C.PhysicsConfig, **kw) -> C.PhysicsConfig:
    return dataclasses.replace(base, name=name, **kw)


# Candidates beyond the registered presets.  On MuJoCo C, Newton converges in ~2 iterations
# at 5 ms (fast hits its cap of 4 in ~10 % of steps), so more iterations cost little there;
# on MuJoCo Warp iterations are nearly free and the time step is what costs.
CANDIDATES: dict[str, C.PhysicsConfig] = {
    # 5 ms, converged Newton (fast's cap of 4 iterations removed).
    "f5-conv": _p("f5-conv", _FAST, iterations=50, ls_iterations=50),
    # 5 ms, converged, elliptic friction cones (exact Coulomb cone instead of 4 pyramid edges).
    "f5-ell": _p("f5-ell", _FAST, iterations=50, ls_iterations=50, cone="elliptic"),
    # 5 ms, converged, elliptic, stiff friction (impratio 10: less creep on slopes).
    "f5-ell-imp10": _p("f5-ell-imp10", _FAST, iterations=50, ls_iterations=50, cone="elliptic", impratio=10.0),
    # 5 ms RK4 (the reference's integrator) with a converged solver.
    "f5-rk4": _p("f5-rk4", _REF, timestep=0.005, iterations=50, ls_iterations=50),
    # 10 ms RK4, converged (two force evaluations per 5 ms: cheaper per simulated second than
    # 2 ms implicit-fast on a GPU, where the step is what costs).
    "f10-rk4": _p("f10-rk4", _REF, timestep=0.01, iterations=50, ls_iterations=50),
    # 2.5 ms implicit-fast, converged.
    "f2.5-conv": _p("f2.5-conv", _FAST, timestep=0.0025, iterations=50, ls_iterations=50),
    # 2 ms implicit-fast, converged (balanced without its 10-iteration cap).
    "f2-conv": _p("f2-conv", _FAST, timestep=0.002, iterations=50, ls_iterations=50),
    # 2.5 ms RK4, converged.
    "f2.5-rk4": _p("f2.5-rk4", _REF, timestep=0.0025, iterations=50, ls_iterations=50),
    # 5 ms semi-implicit Euler, converged: the integrator on which MuJoCo C and MuJoCo Warp
    # agree (under implicit-fast C drops the servo's implicit damping while a joint's torque
    # limit clamps; Warp keeps it: tests/sim/test_warp_backend.py).
    # (= the registered preset `euler`)
    "f5-euler": _p("f5-euler", C.PHYSICS_PRESETS["euler"]),
    # The same at 10 ms (half the GPU steps) and at 2.5 ms.
    "f10-euler": _p("f10-euler", C.PHYSICS_PRESETS["euler"], timestep=0.01),
    "f2.5-euler": _p("f2.5-euler", C.PHYSICS_PRESETS["euler"], timestep=0.0025),
    # `euler` with its Newton loop capped (issue 29: a MuJoCo Warp batch runs until its slowest
    # world converges, ~5 iterations a step for the study's bodies; screened first on euler's
    # own evolved gaits by bench_iteration_cap.py).
    "euler-it3": _p("euler-it3", C.PHYSICS_PRESETS["euler"], iterations=3),
    "euler-it4": _p("euler-it4", C.PHYSICS_PRESETS["euler"], iterations=4),
    # Issue 21's candidates should `euler` miss on ridge-reach hills: `euler` with 10 no-slip
    # iterations after each solve (less creep of feet on slopes); softer and stiffer contacts
    # (solref time constant 0.04 s and 0.01 s = 2 steps, against MuJoCo's 0.02 s); a smaller
    # step (f2.5-euler above: a bound on what a smaller step on slopes only could give).
    # (Box edges: MuJoCo collides box with box in its own box-box routine, with no option.)
    "euler-noslip": _p("euler-noslip", C.PHYSICS_PRESETS["euler"], noslip_iterations=10),
    "euler-soft": _p("euler-soft", C.PHYSICS_PRESETS["euler"], contact_timeconst=0.04),
    "euler-stiff": _p("euler-stiff", C.PHYSICS_PRESETS["euler"], contact_timeconst=0.01),
    # 1 ms implicit-fast (the reference's step, other integrator): is it the integrator?
    "f1-imp": _p("f1-imp", _REF, integrator="implicitfast"),
}


def preset(name: str) -> C.PhysicsConfig:
    if name in C.PHYSICS_PRESETS:
        return C.PHYSICS_PRESETS[name]
    if name in CANDIDATES:
        return CANDIDATES[name]
    raise SystemExit(f"--presets {name!r}: allowed {', '.join([*C.PHYSICS_PRESETS, *CANDIDATES])}")


def terrain_of(label: str) -> C.TerrainConfig:
    """The terrain of an env label: "flat", "hills" (the paper's, first crest 1.1 m ahead),
    "hills@0.45" (hills whose first crest lies 0.45 m ahead of the spawn) or "hills@0.45:0.1225"
    (and 0.1225 m high instead of the paper's 0.35: the height the authors' run simulated)."""
    name, _, where = label.partition("@")
    ridge, _, height = where.partition(":")
    kw = {**({"first_ridge": float(ridge)} if ridge else {}), **({"hill_height": float(height)} if height else {})}
    try:
        return C.TerrainConfig(name, **kw)
    except ValueError as e:
        raise SystemExit(f"--envs {label!r}: {e}") from None


def crest_of(label: str) -> float | None:
    """Distance (m) of the first crest ahead of the spawn; None on flat ground."""
    from mjxevo.body.terrain import is_flat

    t = terrain_of(label)
    return None if is_flat(t) else float(t.first_ridge)


def foot_of(label: str) -> float | None:
    """Distance (m) of the foot of the first ridge's near slope; None on flat ground."""
    crest = crest_of(label)
    return None if crest is None else crest - terrain_of(label).hill_base / 2


def reach(r: dict) -> dict:
    """A run's top-10 counts past the first ridge's foot (on its slope or beyond) and beyond
    its crest: of the candidate's top 10 by the candidate's fitness and by the reference's,
    and of the reference's own top 10 (None on flat ground).  From the run's stored scores,
    so that runs written before these counts existed get them too."""
    crest, foot = crest_of(r["env"]), foot_of(r["env"])
    cand, ref = np.asarray(r["cand"], dtype=float), np.asarray(r["ref"], dtype=float)
    top, ref_top = np.argsort(-cand, kind="stable")[:TOP], np.argsort(-ref, kind="stable")[:TOP]
    out = {}
    for what, at in (("beyond", crest), ("slope", foot)):
        out[f"top_{what}_cand"] = None if at is None else int((cand[top] > at).sum())
        out[f"top_{what}_ref"] = None if at is None else int((ref[top] > at).sum())
        out[f"ref_top_{what}"] = None if at is None else int((ref[ref_top] > at).sum())
    return out


def env_labels(envs: str, first_ridge: float | None, hill_height: float | None = None) -> list[str]:
    """--envs with --first-ridge (and --hill-height) applied to plain "hills"."""
    out = []
    for e in envs.split(","):
        if e == "hills" and (first_ridge is not None or hill_height is not None):
            e = f"hills@{'' if first_ridge is None else f'{first_ridge:g}'}{'' if hill_height is None else f':{hill_height:g}'}"
        terrain_of(e)
        out.append(e)
    return out


def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


# ---- one run -------------------------------------------------------------------------------------


def evolve(name: str, env: str, seeds: list[int], a, folder: Path) -> tuple[list[Path], float]:
    """The short evolutions of the issue under preset ``name``, one per seed, in one lockstep
    group (runs already complete are reused).  The bench re-scores every individual itself,
    so the runs' own end-of-run audit is off."""
    C.PHYSICS_PRESETS.setdefault(name, preset(name))  # run_group looks presets up by name
    cfgs = [RunConfig(
        seed=seed, backend="mujoco", physics=name, generations=a.generations,
        terrain=terrain_of(env),
        learn=C.LearnConfig(budget=a.budget),
        evolve=C.EvolveConfig(population=a.population, offspring=a.offspring, generations=a.generations),
        audit="off",
    ) for seed in seeds]
    t0 = time.perf_counter()
    run_group(cfgs, folder, resume=True, workers=a.workers, quiet=True)
    return [folder / cfg.name / "run.sqlite" for cfg in cfgs], time.perf_counter() - t0


def individuals(db: Path) -> tuple[list[Body], np.ndarray, np.ndarray]:
    """Distinct (genotype, learned controller) individuals of a run and their stored fitness."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    rows = con.execute("SELECT genotype, learned_params, fitness FROM individuals ORDER BY id").fetchall()
    con.close()
    seen, bodies, params, fitness = set(), [], [], []
    for genotype, learned, fit in rows:
        if (genotype, learned) in seen:
            continue
        seen.add((genotype, learned))
        bodies.append(Body.from_json(genotype))
        params.append(json.loads(learned))
        fitness.append(fit)
    x = np.zeros((len(params), max(len(p) for p in params)))
    for i, p in enumerate(params):
        x[i, : len(p)] = p
    return bodies, x, np.array(fitness, dtype=float)


def score(bodies: list[Body], x: np.ndarray, physics: C.PhysicsConfig, env: str, clearance: float, workers: int) -> np.ndarray:
    settings = SimSettings(C.BodyConfig(), terrain_of(env), physics, C.ControlConfig(), C.FitnessConfig(spawn_clearance=clearance))
    backend = MujocoBackend(settings, len(bodies), workers)
    try:
        fitness, _ = backend.evaluate(backend.prepare(bodies), x)
    finally:
        backend.close()
    return fitness


def metrics(cand, cand_p, ref, ref_p) -> dict:
    cand, cand_p, ref, ref_p = (np.asarray(v, dtype=float) for v in (cand, cand_p, ref, ref_p))
    top = np.argsort(-cand, kind="stable")[:TOP]
    ref_top = np.argsort(-ref, kind="stable")[:TOP]
    ratio = np.where(cand[top] > 1e-9, ref[top] / np.where(cand[top] > 1e-9, cand[top], 1.0), np.nan)
    ref_ratio = np.where(ref[ref_top] > 1e-9, ref_p[ref_top] / np.where(ref[ref_top] > 1e-9, ref[ref_top], 1.0), np.nan)
    return {
        "n": int(len(cand)),
        "rho_cand_ref": spearman(cand, ref),
        "rho_ref_ref_p": spearman(ref, ref_p),
        "rho_cand_cand_p": spearman(cand, cand_p),
        "top_mean_cand": float(cand[top].mean()),
        "top_mean_ref": float(ref[top].mean()),
        "top_median_kept": float(np.nanmedian(ratio)),
        "top_mean_kept": float(ref[top].mean() / cand[top].mean()),
        "ref_top_median_kept": float(np.nanmedian(ref_ratio)),
        "ref_top_mean_kept": float(ref_p[ref_top].mean() / ref[ref_top].mean()),
    }


def shortfall(m: dict) -> dict:
    """How far each figure of issue 14's goal is from its threshold (0 where met), on
    (run-averaged) figures: rho in rho units, kept in fractions."""
    return {
        "rho": max(0.0, m["rho_ref_ref_p"] - 0.03 - m["rho_cand_ref"]),
        "own_rho": max(0.0, m["rho_ref_ref_p"] - 0.05 - m["rho_cand_cand_p"]),
        "median_kept": max(0.0, 0.90 - m["top_median_kept"]),
        "mean_kept": max(0.0, m["ref_top_mean_kept"] - 0.10 - m["top_mean_kept"]),
    }


def goal(m: dict) -> dict:
    """Issue 14's goal on (run-averaged) figures; True where met."""
    return {k: v == 0.0 for k, v in shortfall(m).items()}


def run_many(name: str, env: str, seeds: list[int], a) -> list[dict]:
    """Evolve ``seeds`` under preset ``name`` on ``env`` (one lockstep group), then re-score
    every distinct individual of every run in one pool map per physics."""
    physics = preset(name)
    dbs, evolve_s = evolve(name, env, seeds, a, a.work / name / env)
    per_run = [individuals(db) for db in dbs]
    bodies = [b for bs, _, _ in per_run for b in bs]
    width = max(x.shape[1] for _, x, _ in per_run)
    x = np.concatenate([np.pad(xr, ((0, 0), (0, width - xr.shape[1]))) for _, xr, _ in per_run])
    stored = np.concatenate([f for _, _, f in per_run])
    t0 = time.perf_counter()
    cand_p = score(bodies, x, physics, env, 0.1 + PERTURBATION, a.workers)
    ref = stored.copy() if name == "reference" else score(bodies, x, _REF, env, 0.1, a.workers)
    ref_p = cand_p if name == "reference" else score(bodies, x, _REF, env, 0.1 + PERTURBATION, a.workers)
    rescore_s = time.perf_counter() - t0
    out, start = [], 0
    for seed, (bs, xr, _) in zip(seeds, per_run):
        part = slice(start, start + len(bs))
        start += len(bs)
        m = metrics(stored[part], cand_p[part], ref[part], ref_p[part])
        out.append({"preset": name, "env": env, "seed": seed, "group_seeds": seeds,
                    "evolve_wall_s": evolve_s / len(seeds), "rescore_wall_s": rescore_s / len(seeds),  # the group's, shared
                    **m, "cand": stored[part].tolist(), "cand_p": cand_p[part].tolist(), "ref": ref[part].tolist(), "ref_p": ref_p[part].tolist(),
                    "genotypes": [b.to_json() for b in bs], "params": xr.tolist()})
    return out


def run_one(name: str, env: str, seed: int, a) -> dict:
    return run_many(name, env, [seed], a)[0]


# ---- aggregation, cost, table --------------------------------------------------------------------


KEYS = ("rho_cand_ref", "rho_ref_ref_p", "rho_cand_cand_p", "top_mean_cand", "top_mean_ref", "top_median_kept", "top_mean_kept",
        "ref_top_median_kept", "ref_top_mean_kept")
BEYOND_KEYS = ("top_beyond_cand", "top_beyond_ref", "ref_top_beyond", "top_slope_cand", "top_slope_ref", "ref_top_slope")  # reach()


def summary(runs: list[dict]) -> list[dict]:
    rows = []
    for name in dict.fromkeys(r["preset"] for r in runs):
        for env in dict.fromkeys(r["env"] for r in runs):
            rs = [r for r in runs if r["preset"] == name and r["env"] == env]
            if not rs:
                continue
            m = {k: float(np.mean([r[k] for r in rs])) for k in KEYS}
            m["sd"] = {k: float(np.std([r[k] for r in rs], ddof=1)) if len(rs) > 1 else None for k in KEYS}
            counts = [reach(r) for r in rs]
            for k in BEYOND_KEYS:  # mean count of 10 over the runs (None on flat ground)
                vals = [c[k] for c in counts if c[k] is not None]
                m[k] = float(np.mean(vals)) if vals else None
            pooled = {k: np.concatenate([r[k] for r in rs]) for k in ("cand", "cand_p", "ref", "ref_p")}
            m["pooled"] = {"rho_cand_ref": spearman(pooled["cand"], pooled["ref"]), "rho_ref_ref_p": spearman(pooled["ref"], pooled["ref_p"]),
                           "rho_cand_cand_p": spearman(pooled["cand"], pooled["cand_p"])}
            m["worst_rho_cand_ref"] = float(min(r["rho_cand_ref"] for r in rs))
            m["worst_top_median_kept"] = float(min(r["top_median_kept"] for r in rs))
            rows.append({"preset": name, "env": env, "runs": len(rs), "seeds": [r["seed"] for r in rs],
                         "individuals": int(sum(r["n"] for r in rs)), **m, "goal": goal(m), "shortfall": shortfall(m)})
    return rows


def closeness(summary_rows: list[dict]) -> list[tuple[str, float, bool]]:
    """Per preset evolved on every terrain: (name, total shortfall over the terrains' goal
    figures, goal met on all of them), best first.  The reference itself is not a candidate."""
    envs = {s["env"] for s in summary_rows}
    out = []
    for name in dict.fromkeys(s["preset"] for s in summary_rows):
        rows = [s for s in summary_rows if s["preset"] == name]
        if name == "reference" or {s["env"] for s in rows} != envs:
            continue
        out.append((name, float(sum(sum(s["shortfall"].values()) for s in rows)), all(all(s["goal"].values()) for s in rows)))
    return sorted(out, key=lambda t: t[1])


def cost(result: dict, names: list[str], n_bodies: int) -> list[dict]:
    """CPU s per 30-s evaluation of each preset on the same evolved individuals (one process)."""
    out = []
    for env in dict.fromkeys(r["env"] for r in result["runs"]):
        pool = [(r["ref"][i], g, r["params"][i]) for r in result["runs"] if r["env"] == env for i, g in enumerate(r["genotypes"])]
        pool.sort(key=lambda t: -t[0])  # the fittest gaits (they move the most, touch the most)
        chosen = pool[:n_bodies]
        bodies = [Body.from_json(g) for _, g, _ in chosen]
        x = np.zeros((len(chosen), max(len(p) for *_, p in chosen)))
        for i, (*_, p) in enumerate(chosen):
            x[i, : len(p)] = p
        for name in names:
            t0 = time.process_time()
            score(bodies, x, preset(name), env, 0.1, workers=1)
            s = (time.process_time() - t0) / len(bodies)
            out.append({"preset": name, "env": env, "bodies": len(bodies), "cpu_s_per_eval": s})
            print(f"cost {env:5} {name:14} {s:.3f} CPU s per 30-s evaluation", flush=True)
    return out


def describe(name: str) -> str:
    p = preset(name)
    extra = "".join([f", {p.cone}" if p.cone != "pyramidal" else "", f", impratio {p.impratio:g}" if p.impratio != 1 else "",
                     f", noslip {p.noslip_iterations}" if p.noslip_iterations else ""])
    return f"{p.timestep * 1e3:g} ms {p.integrator}, Newton {p.iterations}/{p.ls_iterations}{extra}"


def table(result: dict) -> str:
    cost_of = {(c["preset"], c["env"]): c["cpu_s_per_eval"] for c in result.get("cost", [])}
    lines = ["| preset | terrain | runs | individuals | C s/eval | rho(p, ref) | rho(ref, ref') | rho(p, p') | top-10 mean p -> ref (m) "
             "| top-10 median kept | top-10 mean kept (ref's own) | of the top 10, beyond the first crest (past its foot), p / ref | goal |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def beyond(s: dict) -> str:
        if s.get("top_beyond_cand") is None:
            return ""
        if s["preset"] == "reference":
            return f"{s['top_beyond_cand']:.1f} (slope {s['top_slope_cand']:.1f})"
        return f"{s['top_beyond_cand']:.1f} / {s['top_beyond_ref']:.1f} (slope {s['top_slope_cand']:.1f} / {s['top_slope_ref']:.1f})"
    for s in result["summary"]:
        c = cost_of.get((s["preset"], s["env"]))
        if s["preset"] == "reference":  # evolved under the reference: the protocol's own ceiling
            lines.append(
                f"| reference ({describe('reference')}), evolved under itself | {s['env']} | {s['runs']} | {s['individuals']} | {'' if c is None else f'{c:.3f}'} "
                f"| | {s['rho_ref_ref_p']:.2f} | = | {s['top_mean_cand']:.3f} -> itself +1e-6 m: {s['top_mean_cand'] * s['ref_top_mean_kept']:.3f} "
                f"| {100 * s['ref_top_median_kept']:.0f} % | {100 * s['ref_top_mean_kept']:.0f} % | {beyond(s)} | (ceiling) |")
            continue
        met = "yes" if all(s["goal"].values()) else "no: " + ", ".join(f"{k} -{v:.2f}" for k, v in s["shortfall"].items() if v > 0)
        lines.append(
            f"| {s['preset']} ({describe(s['preset'])}) | {s['env']} | {s['runs']} | {s['individuals']} | {'' if c is None else f'{c:.3f}'} "
            f"| {s['rho_cand_ref']:.2f} (min {s['worst_rho_cand_ref']:.2f}) | {s['rho_ref_ref_p']:.2f} | {s['rho_cand_cand_p']:.2f} "
            f"| {s['top_mean_cand']:.3f} -> {s['top_mean_ref']:.3f} | {100 * s['top_median_kept']:.0f} % (min {100 * s['worst_top_median_kept']:.0f} %) "
            f"| {100 * s['top_mean_kept']:.0f} % ({100 * s['ref_top_mean_kept']:.0f} %) | {beyond(s)} | {met} |")
    ranked = closeness(result["summary"])
    if ranked:
        lines += ["", f"Total shortfall from the goal over the terrains ({', '.join(sorted({s['env'] for s in result['summary']}))}; 0 = met): "
                  + ", ".join(f"{n} {v:.2f}{' (met)' if ok else ''}" for n, v, ok in ranked)]
    return "\n".join(lines)


def merge(paths: list[Path]) -> dict:
    """The runs of several result JSONs (the first holding a (preset, terrain, seed) wins) and
    their cost entries (the mean where several calls timed the same preset and terrain)."""
    result: dict = {"runs": [], "merged_from": []}
    seen, costs, presets = set(), {}, {}
    for path in paths:
        part = json.loads(Path(path).read_text())
        result["merged_from"].append({"file": str(path), "command": part.get("command"), "date": part.get("date"),
                                      "machine": part.get("machine"), "runs": len(part.get("runs", []))})
        for key in ("bench", "machine", "protocol"):
            result.setdefault(key, part.get(key))
        presets.update(part.get("presets", {}))
        for r in part.get("runs", []):
            if (r["preset"], r["env"], r["seed"]) not in seen:
                seen.add((r["preset"], r["env"], r["seed"]))
                result["runs"].append(r)
        for c in part.get("cost", []):
            costs.setdefault((c["preset"], c["env"]), []).append(c)
    result["presets"] = presets
    result["cost"] = [{"preset": k[0], "env": k[1], "bodies": int(sum(c["bodies"] for c in cs)),
                       "cpu_s_per_eval": float(np.mean([c["cpu_s_per_eval"] for c in cs])), "calls": len(cs)} for k, cs in costs.items()]
    result["summary"] = summary(result["runs"])
    result["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return result


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="fast,balanced", help=f"registered: {', '.join(C.PHYSICS_PRESETS)}; candidates: {', '.join(CANDIDATES)}")
    p.add_argument("--envs", default="flat,hills", help="flat, hills (first crest 1.1 m ahead), hills@D (first crest D m ahead) or hills@D:H (and H m high)")
    p.add_argument("--first-ridge", type=float, help="m: move the first crest of every plain 'hills' entry of --envs this far ahead (issue 21: 0.45)")
    p.add_argument("--hill-height", type=float, help="m: and make them this high (paper 0.35; the authors' run simulated 0.1225)")
    p.add_argument("--seeds", default="1-3")
    p.add_argument("--budget", type=int, default=20)
    p.add_argument("--population", type=int, default=10)
    p.add_argument("--offspring", type=int, default=6)
    p.add_argument("--generations", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--group-seeds", action="store_true", help="evolve every missing seed of a preset and terrain in one lockstep group")
    p.add_argument("--time-budget", type=float, help="s: start no new group, nor the cost phase, after this long (what is done is written)")
    p.add_argument("--cost-bodies", type=int, default=12, help="evolved individuals per terrain timed in the cost phase (0: skip it)")
    p.add_argument("--work", type=Path, default=Path("/tmp/mjxevo-evolved-fidelity"), help="run folders (reused when complete)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "evolved-fidelity.json")
    p.add_argument("--merge", type=Path, nargs="+", help="result JSONs to join into --out (no simulation)")
    a = p.parse_args()
    if a.merge:
        result = merge(a.merge)
        write_json(a.out, result)
        print(table(result))
        print(f"wrote {a.out} ({len(result['runs'])} runs from {len(a.merge)} files)")
        return 0
    started = time.perf_counter()
    names = a.presets.split(",")
    for n in names:
        preset(n)
    seeds = parse_int_list(a.seeds, "--seeds")
    envs = env_labels(a.envs, a.first_ridge, a.hill_height)
    result = json.loads(a.out.read_text()) if a.out.exists() else {"runs": []}
    result.update(bench="evolved_fidelity", machine=f"{platform.node()} {platform.machine()} {platform.processor()}",
                  command=" ".join(sys.argv), protocol={k: getattr(a, k) for k in ("budget", "population", "offspring", "generations", "workers")},
                  presets={n: dataclasses.asdict(preset(n)) for n in {*names, *(r["preset"] for r in result["runs"])}})
    done = {(r["preset"], r["env"], r["seed"]) for r in result["runs"]}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    # Seed-major (every preset gets its first runs before anyone gets a third), or with
    # --group-seeds one group of all missing seeds per preset and terrain, in the order given.
    if a.group_seeds:
        jobs = [(name, env, [s for s in seeds if (name, env, s) not in done]) for env in envs for name in names]
    else:
        jobs = [(name, env, [seed]) for seed in seeds for env in envs for name in names if (name, env, seed) not in done]
    over = False
    for name, env, group in jobs:
        if not group:
            continue
        if a.time_budget is not None and time.perf_counter() - started > a.time_budget:
            print(f"time budget {a.time_budget:.0f} s spent: not starting {name} {env} seeds {group}", flush=True)
            over = True
            continue
        for r in run_many(name, env, group, a):
            result["runs"].append(r)
            print(f"{name:14} {env:5} seed {r['seed']}: n {r['n']}  rho(p,ref) {r['rho_cand_ref']:.2f}  rho(ref,ref') {r['rho_ref_ref_p']:.2f}  "
                  f"rho(p,p') {r['rho_cand_cand_p']:.2f}  top10 {r['top_mean_cand']:.3f} -> {r['top_mean_ref']:.3f}  "
                  f"median kept {100 * r['top_median_kept']:.0f} %  mean kept {100 * r['top_mean_kept']:.0f} % "
                  f"(ref's own {100 * r['ref_top_mean_kept']:.0f} %)"
                  + ("" if (c := reach(r))["top_beyond_cand"] is None else
                     f"  of the top 10: beyond the crest {c['top_beyond_cand']} / {c['top_beyond_ref']}, past the foot {c['top_slope_cand']} / {c['top_slope_ref']}")
                  + f"  [{r['evolve_wall_s']:.0f} + {r['rescore_wall_s']:.0f} s]", flush=True)
        result["summary"] = summary(result["runs"])
        result["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
        write_json(a.out, result)
    result["summary"] = summary(result["runs"])
    over = over or (a.time_budget is not None and time.perf_counter() - started > a.time_budget)
    if a.cost_bodies and not over and result["runs"]:
        result["cost"] = cost(result, list(dict.fromkeys([*(s["preset"] for s in result["summary"]), "reference"])), a.cost_bodies)
    write_json(a.out, result)
    print(table(result))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
