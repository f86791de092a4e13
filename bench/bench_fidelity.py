"""Fidelity of the physics presets: rank correlation of fitness against `reference`.

For >= 200 random (body, controller) pairs per terrain, every preset's fitness (MuJoCo C)
is compared with the reference preset's by Spearman's rho, next to the noise ceiling:
reference vs reference with the initial core height perturbed by 1e-6 m.  With ``--mjx``
the default preset is also run through the batched MJX backend (same pairs) and
compared with MuJoCo C on the same preset.  The default preset should be the fastest
one whose rho stays >= 0.9.

    python bench/bench_fidelity.py --pairs 200 --workers 16 --out bench/fidelity.json [--mjx]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from harness import write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjxevo.body import random_body  # noqa: E402
from mjxevo.body.mjcf import body_to_mjcf  # noqa: E402
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig  # noqa: E402
from mjxevo.control import hinge_genes  # noqa: E402


def _evaluate(task):
    import mujoco

    from mjxevo.sim.backends.cpu import CpuJob, compiled_model, rollout

    xml, genes, neighbours, perturb = task
    model = compiled_model(xml)
    if perturb:
        model = mujoco.MjModel.from_xml_string(xml)
        model.body_pos[1, 2] += perturb
        model.qpos0[2] += perturb
    t0 = time.perf_counter()
    r = rollout(CpuJob(xml, genes, neighbours), ControlConfig(), FitnessConfig(), BodyConfig().geometry.joint_range, model=model)
    return r.fitness, r.nonfinite, time.perf_counter() - t0


def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int, default=200)
    p.add_argument("--envs", default="flat,hills")
    p.add_argument("--presets", default=",".join(k for k in PHYSICS_PRESETS if k != "reference"))
    p.add_argument("--workers", type=int, default=os.cpu_count())
    p.add_argument("--mjx", action="store_true", help="also run the default preset on MJX and compare with MuJoCo C")
    p.add_argument("--mjx-preset", default="fast")
    p.add_argument("--no-reference", action="store_true", help="skip the reference rows (e.g. on the GPU host: compare MJX with C only)")
    p.add_argument("--out", type=Path, default=Path("bench/fidelity.json"))
    a = p.parse_args()
    body_cfg = BodyConfig()
    presets = ([] if a.no_reference else ["reference"]) + a.presets.split(",")
    result = {"bench": "fidelity", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "pairs": a.pairs, "workers": a.workers, "rows": []}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    with ctx.Pool(a.workers) as pool:
        for env in a.envs.split(","):
            rng = np.random.default_rng(7)
            bodies = [random_body(rng, int(rng.integers(5, 16)), 4) for _ in range(a.pairs)]
            learned = rng.random((a.pairs, 40))
            genes = [hinge_genes(b, learned[i]) for i, b in enumerate(bodies)]
            fit: dict[str, np.ndarray] = {}
            secs: dict[str, float] = {}
            for name in presets + ([] if a.no_reference else ["reference+1e-6"]):
                physics = PHYSICS_PRESETS[name.split("+")[0]]
                perturb = 1e-6 if "+" in name else 0.0
                tasks = [(body_to_mjcf(b, body_cfg, TerrainConfig(env), physics), genes[i], b.neighbour_matrix(), perturb) for i, b in enumerate(bodies)]
                out = pool.map(_evaluate, tasks, chunksize=1)
                fit[name] = np.array([o[0] for o in out])
                secs[name] = float(np.mean([o[2] for o in out]))
                nonfinite = int(sum(o[1] for o in out))
                row = {"env": env, "preset": name, "seconds_per_eval": secs[name], "nonfinite": nonfinite,
                       "mean_fitness": float(fit[name].mean()), "fitness": fit[name].tolist()}
                if name != "reference" and "reference" in fit:
                    row["spearman_vs_reference"] = spearman(fit[name], fit["reference"])
                result["rows"].append(row)
                print(f"{env:6} {name:16} {secs[name]:7.3f} s/eval  rho={row.get('spearman_vs_reference', 1.0):.3f}  nonfinite={nonfinite}", flush=True)
                write_json(a.out, result)
            if a.mjx:
                from mjxevo.sim.backends.mjx_backend import MjxSimulator

                physics = PHYSICS_PRESETS[a.mjx_preset]
                sim = MjxSimulator(body_cfg, TerrainConfig(env), physics, ControlConfig(), FitnessConfig(), batch_size=a.pairs)
                t0 = time.perf_counter()
                f, bad = sim.evaluate(bodies, learned.astype(np.float32))
                row = {"env": env, "preset": f"mjx-{a.mjx_preset}", "wall_s_incl_compile": time.perf_counter() - t0,
                       "nonfinite": int(np.asarray(bad).sum()), "mean_fitness": float(np.mean(f)), "fitness": np.asarray(f).tolist(),
                       "spearman_vs_mujoco_same_preset": spearman(f, fit[a.mjx_preset])}
                if "reference" in fit:
                    row["spearman_vs_reference"] = spearman(f, fit["reference"])
                result["rows"].append(row)
                print(f"{env:6} mjx-{a.mjx_preset:12} rho vs reference={row.get('spearman_vs_reference', float('nan')):.3f} vs C {a.mjx_preset}={row['spearman_vs_mujoco_same_preset']:.3f}", flush=True)
                write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
