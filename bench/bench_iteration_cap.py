"""A cap on the Newton iterations, screened on the gaits evolution selected under `euler` (issue 29), MuJoCo C.

Why: MuJoCo Warp runs the Newton loop of a batch until its slowest world converges (a CUDA
graph while-node over `nsolving`, ../shared/WARP-NOTES.md), so a batch of the study's bodies
pays ~5.4 iterations a step where a lone body needs ~1.4 (bench_solver_iterations.py).
`opt.iterations` caps that loop for every world.  Whether a cap is physics evolution can
trust is decided by bench_evolved_fidelity.py (evolving under the cap); this screen is the
cheap step before it: the individuals that issue 14's and issue 21's `euler` evolutions
selected (their genotypes, learned controllers and reference scores are stored in
bench/evolved-fidelity.json and bench/ridge-reach-cpu.json) are re-scored under

- `euler` itself (it must reproduce the stored fitness: else the screen measures drift),
- `euler` with its Newton loop capped at K iterations, and the same moved 1e-6 m,

and each run's figures are issue 14's: rho(capped, reference), rho(capped, capped+1e-6 m),
the top 10's median and mean kept under the reference, beside `euler`'s own from the JSON;
plus rho(capped, euler) and how far each capped score is from `euler`'s.  A cap that changes
these gaits by less than their own 1e-6-m sensitivity is a candidate for the real
measurement; one that changes them more is not.

Also printed: the Newton iterations of a batch of those individuals at every step under
`euler` (mean over steps of the batch's slowest body), uncapped and at each cap, i.e. how
many solver iterations a MuJoCo Warp rollout of that batch would run.

    python bench/bench_iteration_cap.py --caps 2,3,4 --workers 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from mjxevo import config as C  # noqa: E402
from mjxevo.body.genotype import Body  # noqa: E402
from bench_evolved_fidelity import PERTURBATION, metrics, score, shortfall, spearman, terrain_of  # noqa: E402
from bench_solver_iterations import iterations  # noqa: E402
from mjxevo.run import RunConfig  # noqa: E402
from harness import Table, write_json  # noqa: E402

SOURCES = {"bench/evolved-fidelity.json": ("f5-euler", "euler"), "bench/ridge-reach-cpu.json": ("euler",)}
EULER = C.PHYSICS_PRESETS["euler"]


def euler_runs() -> list[dict]:
    """Every stored run evolved under `euler` (issue 14's `f5-euler` is the same preset)."""
    out = []
    for path, names in SOURCES.items():
        for r in json.loads((ROOT / path).read_text())["runs"]:
            if r["preset"] in names:
                out.append({**r, "source": path})
    return out


def capped(k: int) -> C.PhysicsConfig:
    return dataclasses.replace(EULER, name=f"euler-it{k}", iterations=k)


def batch_iterations(bodies: list[Body], x: np.ndarray, env: str, caps: list[int], duration: float) -> dict:
    """Newton iterations per physics step of each body under `euler` (MuJoCo C, own model;
    `bench_solver_iterations.iterations`) for ``duration`` s: the mean over steps of the
    slowest body's count (what a MuJoCo Warp batch of them runs), uncapped and capped."""
    cfg = RunConfig(physics="euler", terrain=terrain_of(env))
    per_body = np.stack([iterations(cfg, body, xi, duration, EULER.tolerance) for body, xi in zip(bodies, x)])
    slowest = per_body.max(axis=0)
    return {"mean_body": float(per_body.mean()), "batch": float(slowest.mean()),
            **{f"batch_cap{k}": float(np.minimum(slowest, k).mean()) for k in caps}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--caps", default="2,3,4", help="Newton iteration caps to screen")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "iteration-cap-cpu.json")
    a = p.parse_args()
    caps = [int(v) for v in a.caps.split(",")]
    runs = euler_runs()
    result = {"bench": "iteration_cap", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.node(), "argv": sys.argv[1:],
              "euler": dataclasses.asdict(EULER), "caps": caps, "runs": [], "summary": []}
    t = Table([("env", 18, ""), ("seed", 4, ""), ("physics", 10, ""), ("rho(p,ref)", 10, ".3f"), ("rho(p,p')", 9, ".3f"),
               ("rho(p,euler)", 12, ".3f"), ("|p-euler| m", 11, ".4f"), ("med kept", 8, ".2f"), ("mean kept", 9, ".2f"), ("shortfall", 9, ".3f")])
    t.print_header()
    for r in runs:
        bodies = [Body.from_json(g) for g in r["genotypes"]]
        x = np.asarray(r["params"], dtype=float)
        stored, ref, ref_p = (np.asarray(r[k], dtype=float) for k in ("cand", "ref", "ref_p"))
        t0 = time.perf_counter()
        again = score(bodies, x, EULER, r["env"], 0.1, a.workers)
        row = {"source": r["source"], "env": r["env"], "seed": r["seed"], "n": len(bodies),
               "euler_reproduced_max_abs_m": float(np.max(np.abs(again - stored))),
               "euler": {**metrics(stored, np.asarray(r["cand_p"], dtype=float), ref, ref_p)}}
        row["euler"]["shortfall"] = sum(shortfall(row["euler"]).values())
        t.print_row(r["env"], str(r["seed"]), "euler", row["euler"]["rho_cand_ref"], row["euler"]["rho_cand_cand_p"], 1.0,
              row["euler_reproduced_max_abs_m"], row["euler"]["top_median_kept"], row["euler"]["top_mean_kept"], row["euler"]["shortfall"])
        for k in caps:
            phys = capped(k)
            cand = score(bodies, x, phys, r["env"], 0.1, a.workers)
            cand_p = score(bodies, x, phys, r["env"], 0.1 + PERTURBATION, a.workers)
            m = metrics(cand, cand_p, ref, ref_p)
            m.update(rho_cand_euler=spearman(cand, stored), mean_abs_from_euler_m=float(np.mean(np.abs(cand - stored))),
                     euler_own_mean_abs_m=float(np.mean(np.abs(np.asarray(r["cand_p"]) - stored))),
                     shortfall=sum(shortfall(m).values()), cand=cand.tolist(), cand_p=cand_p.tolist())
            row[f"cap{k}"] = m
            t.print_row("", "", phys.name, m["rho_cand_ref"], m["rho_cand_cand_p"], m["rho_cand_euler"], m["mean_abs_from_euler_m"],
                  m["top_median_kept"], m["top_mean_kept"], m["shortfall"])
        row["seconds"] = time.perf_counter() - t0
        result["runs"].append(row)
        write_json(a.out, result)
    for env in dict.fromkeys(r["env"] for r in result["runs"]):
        rows = [r for r in result["runs"] if r["env"] == env]
        for name in ["euler", *[f"cap{k}" for k in caps]]:
            ms = [r[name] for r in rows]
            s = {key: float(np.mean([m[key] for m in ms])) for key in ("rho_cand_ref", "rho_cand_cand_p", "rho_ref_ref_p", "top_median_kept",
                                                                      "top_mean_kept", "ref_top_mean_kept")}
            s.update(env=env, physics=name, runs=len(rows), shortfall=sum(shortfall(s).values()))
            if name != "euler":
                s.update(rho_cand_euler=float(np.mean([m["rho_cand_euler"] for m in ms])),
                         mean_abs_from_euler_m=float(np.mean([m["mean_abs_from_euler_m"] for m in ms])),
                         euler_own_mean_abs_m=float(np.mean([m["euler_own_mean_abs_m"] for m in ms])))
            result["summary"].append(s)
    print("\nmeans over runs (shortfall: issue 14's, on the run-averaged figures)")
    st = Table([("env", 18, ""), ("physics", 8, ""), ("runs", 4, "d"), ("rho(p,ref)", 10, ".3f"), ("rho(ref,ref')", 13, ".3f"),
                ("rho(p,p')", 9, ".3f"), ("med kept", 8, ".2f"), ("mean kept", 9, ".2f"), ("shortfall", 9, ".3f"), ("rho(p,euler)", 12, ".3f"),
                ("|p-euler|", 9, ".4f"), ("|e'-e|", 8, ".4f")])
    st.print_header()
    for s in result["summary"]:
        st.print_row(s["env"], s["physics"], s["runs"], s["rho_cand_ref"], s["rho_ref_ref_p"], s["rho_cand_cand_p"], s["top_median_kept"],
               s["top_mean_kept"], s["shortfall"], s.get("rho_cand_euler", 1.0), s.get("mean_abs_from_euler_m", 0.0), s.get("euler_own_mean_abs_m", 0.0))
    # How many Newton iterations a batch of these individuals asks for (one run per terrain, 3 s).
    result["batch_iterations"] = {}
    for env in dict.fromkeys(r["env"] for r in runs):
        rs = [r for r in runs if r["env"] == env]
        bodies = [Body.from_json(g) for r in rs for g in r["genotypes"]]
        x = np.concatenate([np.asarray(r["params"], dtype=float) for r in rs])
        result["batch_iterations"][env] = {"bodies": len(bodies), **batch_iterations(bodies, x, env, caps, 3.0)}
        print(f"{env}: {result['batch_iterations'][env]}")
    write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
