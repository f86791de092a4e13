"""Robot self-collision (SPEC 1, issue 14): how often bodies interpenetrate, what it costs.

Sections (``--only`` picks some):

- ``overlaps``: how often the EA would make a body whose boxes of separate rigid parts
  interpenetrate at rest (a hinge is longer than a grid cell), were only cells checked:
  initial bodies (random_body), add mutations and crossovers of such populations.
- ``cull``: MuJoCo C rollouts with self-collision; after every control tick, the robot-robot
  geom pairs in contact and their rank by MJX's bounding-sphere cull (sphere gap among all
  pairs the parent filter allows): the largest rank is the smallest `max_geom_pairs` that
  keeps every robot-robot contact.  Bodies: random controllers, or with ``--from-json``
  the evolved individuals of bench_evolved_fidelity.py (what selection produces).
- ``cost-c``: MuJoCo C CPU seconds per 30-s evaluation, self-collision on and off.
- ``mjx``: padded MJX rollout wall time, self-collision on and off (CPU here, or a GPU).

    python bench/bench_self_collision.py --out bench/self-collision-cpu.json
    python3 bench/bench_self_collision.py --only mjx --batches 150,900 --duration 1 --out /tmp/sc-gpu.json   # GPU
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

from mjxevo import config as C  # noqa: E402
from mjxevo.body import random_body  # noqa: E402
from mjxevo.body.genotype import Body, add_random_module  # noqa: E402
from mjxevo.body.layout import layout, rest_overlaps  # noqa: E402
from mjxevo.body.mjcf import body_to_mjcf  # noqa: E402
from mjxevo.control import hinge_genes  # noqa: E402
from mjxevo.evolve import crossover_with_bounds  # noqa: E402
from harness import write_json  # noqa: E402  (bench/ on the path)

BODY_ON = C.BodyConfig()
BODY_OFF = dataclasses.replace(BODY_ON, self_collision=False)
GEOM = BODY_ON.geometry


def _overlaps(body: Body) -> bool:
    return bool(rest_overlaps(layout(body, GEOM)))


def overlaps(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for lo, hi in ((5, 10), (10, 19), (5, 30)):
        bodies = [random_body(rng, int(rng.integers(lo, hi + 1)), 4) for _ in range(n)]
        depth = [max(d for *_, d in o) for o in (rest_overlaps(layout(b, GEOM)) for b in bodies) if o]
        out[f"initial {lo}-{hi} modules"] = {"bodies": n, "overlapping": len(depth), "fraction": len(depth) / n,
                                              "max_depth_m": max(depth, default=0.0), "median_depth_m": float(np.median(depth)) if depth else 0.0}
        # One add (cells only) on every valid body of that population: how often it interpenetrates.
        valid = [b for b in bodies if not _overlaps(b)]
        adds = 0
        for b in valid:
            child = b.copy()
            adds += add_random_module(child, rng, 0.5) and _overlaps(child)
        out[f"add mutation on {lo}-{hi}"] = {"adds": len(valid), "overlapping": int(adds), "fraction": adds / max(1, len(valid))}
        # Crossovers of valid pairs, pruned by cells only.
        cross = 0
        pairs = len(valid) // 2
        for k in range(pairs):
            (ca, cb), _ = crossover_with_bounds(rng, valid[2 * k], valid[2 * k + 1], None)
            cross += _overlaps(ca) + _overlaps(cb)
        out[f"crossover of {lo}-{hi}"] = {"children": 2 * pairs, "overlapping": int(cross), "fraction": cross / max(1, 2 * pairs)}
    for k, v in out.items():
        print(f"overlaps  {k:28} {v}", flush=True)
    return out


def _jobs(a, env: str):
    """(body, per-hinge genes) pairs: evolved individuals, or random bodies with random controllers."""
    if a.from_json:
        runs = [r for r in json.loads(Path(a.from_json).read_text())["runs"] if r["env"] == env]
        pool = sorted(((r["ref"][i], g, p) for r in runs for i, (g, p) in enumerate(zip(r["genotypes"], r["params"]))), key=lambda t: -t[0])
        return [(Body.from_json(g), hinge_genes(Body.from_json(g), np.array(p))) for _, g, p in pool[: a.bodies]]
    rng = np.random.default_rng(a.seed)
    bodies = [random_body(rng, int(rng.integers(5, 31)), 4, geometry=GEOM) for _ in range(a.bodies)]
    return [(b, hinge_genes(b, rng.random(40))) for b in bodies]


def cull(a) -> list[dict]:
    import mujoco

    from mjxevo.control import control_step, decode_genes

    rows = []
    for env in a.envs.split(","):
        terrain = C.TerrainConfig(env, first_ridge=0.3) if env == "hills" else C.TerrainConfig(env)
        worst_rank, contacts_max, ticks_with, worst_terrain_rank = 0, 0, 0, 0
        self_ranks, terrain_ranks, ticks = [], [], 0  # per tick with such contacts: the rank needed
        for body, genes in _jobs(a, env):
            m = mujoco.MjModel.from_xml_string(body_to_mjcf(body, BODY_ON, terrain, C.PHYSICS_PRESETS[a.preset]))
            d = mujoco.MjData(m)
            robot = np.flatnonzero(m.geom_bodyid > 0)
            b_of = m.geom_bodyid
            parent = m.body_parentid
            g1, g2 = np.triu_indices(len(robot), 1)
            g1, g2 = robot[g1], robot[g2]
            allowed = (b_of[g1] != b_of[g2]) & (parent[b_of[g1]] != b_of[g2]) & (parent[b_of[g2]] != b_of[g1])
            g1, g2 = g1[allowed], g2[allowed]
            # Robot-terrain box pairs (hills: the ridge boxes), culled in their own group.
            boxes = np.flatnonzero((m.geom_bodyid == 0) & (m.geom_type == mujoco.mjtGeom.mjGEOM_BOX))
            t1, t2 = np.repeat(boxes, len(robot)), np.tile(robot, len(boxes))
            params, nb = decode_genes(genes), body.neighbour_matrix()
            phase = np.zeros(len(genes))
            substeps = int(round(0.05 / m.opt.timestep))
            for _ in range(int(a.cull_duration / 0.05)):
                ticks += 1
                target, phase = control_step(phase, d.sensordata[: len(genes)], params, nb, C.ControlConfig(), GEOM.joint_range, np)
                d.ctrl[0::2] = target
                mujoco.mj_step(m, d, substeps)
                on_boxes = {(min(c.geom1, c.geom2), max(c.geom1, c.geom2)) for c in d.contact[: d.ncon]
                            if c.dist < 0 and (b_of[c.geom1] == 0) != (b_of[c.geom2] == 0) and min(c.geom1, c.geom2) in boxes}
                if on_boxes:
                    gap = np.linalg.norm(d.geom_xpos[t1] - d.geom_xpos[t2], axis=1) - m.geom_rbound[t1] - m.geom_rbound[t2]
                    rank = {(int(t1[i]), int(t2[i])): r + 1 for r, i in enumerate(np.argsort(gap, kind="stable"))}
                    terrain_ranks.append(max(rank[p] for p in on_boxes))
                    worst_terrain_rank = max(worst_terrain_rank, terrain_ranks[-1])
                touching = {(min(c.geom1, c.geom2), max(c.geom1, c.geom2)) for c in d.contact[: d.ncon]
                            if b_of[c.geom1] > 0 and b_of[c.geom2] > 0 and c.dist < 0}
                if not touching:
                    continue
                ticks_with += 1
                contacts_max = max(contacts_max, sum(1 for c in d.contact[: d.ncon] if b_of[c.geom1] > 0 and b_of[c.geom2] > 0 and c.dist < 0))
                gap = np.linalg.norm(d.geom_xpos[g1] - d.geom_xpos[g2], axis=1) - m.geom_rbound[g1] - m.geom_rbound[g2]
                order = np.argsort(gap, kind="stable")
                rank = {(int(g1[i]), int(g2[i])): r + 1 for r, i in enumerate(order)}
                self_ranks.append(max(rank[p] for p in touching))
                worst_rank = max(worst_rank, self_ranks[-1])
        row = {"env": env, "bodies": a.bodies, "source": "evolved" if a.from_json else "random", "seconds": a.cull_duration,
               "ticks_with_self_contact": ticks_with, "max_self_contacts": contacts_max, "max_cull_rank_needed": worst_rank,
               "max_terrain_box_rank_needed": worst_terrain_rank, "ticks": ticks,
               # Ticks on which a cull of K pairs would have dropped a contact, per K.
               "ticks_needing_more_than": {k: {"self": int(sum(r > k for r in self_ranks)), "terrain_boxes": int(sum(r > k for r in terrain_ranks))}
                                           for k in (16, 32, 64, 128, 256)}}
        print(f"cull      {row}", flush=True)
        rows.append(row)
    return rows


def cost_c(a) -> list[dict]:
    from mjxevo.sim.backends.cpu import CpuJob, rollout

    rows = []
    for env in a.envs.split(","):
        jobs = _jobs(a, env)[: a.cost_bodies]
        for preset in a.cost_presets.split(","):
            for label, body_cfg in (("on", BODY_ON), ("off", BODY_OFF)):
                t0 = time.process_time()
                for body, genes in jobs:
                    xml = body_to_mjcf(body, body_cfg, C.TerrainConfig(env), C.PHYSICS_PRESETS[preset])
                    rollout(CpuJob(xml, genes, body.neighbour_matrix()), C.ControlConfig(), C.FitnessConfig(), GEOM.joint_range)
                s = (time.process_time() - t0) / len(jobs)
                rows.append({"env": env, "preset": preset, "self_collision": label, "bodies": len(jobs), "cpu_s_per_eval": s})
                print(f"cost-c    {env:5} {preset:10} self-collision {label:3}: {s:.3f} CPU s per 30-s evaluation", flush=True)
    return rows


def mjx_cost(a) -> list[dict]:
    import jax

    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    rows = []
    control = C.ControlConfig(duration=a.duration)
    for env in a.envs.split(","):
        rng = np.random.default_rng(a.seed)
        bodies = [random_body(rng, int(rng.integers(5, 16)), 4, geometry=GEOM) for _ in range(64)]
        for batch in (int(b) for b in a.batches.split(",")):
            chosen = [bodies[i % len(bodies)] for i in range(batch)]
            learned = rng.random((batch, 40)).astype(np.float32)
            for label, body_cfg in (("off", BODY_OFF), ("on", BODY_ON)):
                sim = MjxSimulator(body_cfg, C.TerrainConfig(env), C.PHYSICS_PRESETS[a.preset], control, C.FitnessConfig(), batch_size=batch)
                stacked = sim.stack(chosen, context=bodies)
                t0 = time.perf_counter()
                jax.block_until_ready(sim.rollout(stacked, learned))
                compile_s = time.perf_counter() - t0
                runs, cpu = [], []
                for _ in range(a.repeats):
                    t0, c0 = time.perf_counter(), time.process_time()
                    jax.block_until_ready(sim.rollout(stacked, learned))
                    runs.append(time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)  # on a shared CPU host: what the rollout itself used
                steps = control.control_steps * C.PHYSICS_PRESETS[a.preset].substeps(control.control_dt)
                row = {"env": env, "batch": batch, "self_collision": label, "device": str(jax.devices()[0]), "template_nodes": sim.template.n_nodes,
                       "template_geoms": sim.template.n_geoms, "compile_s": compile_s, "run_s": min(runs), "ms_per_step": 1e3 * min(runs) / steps,
                       "cpu_ms_per_step": 1e3 * min(cpu) / steps}
                rows.append(row)
                print(f"mjx       {env:5} batch {batch:4} self-collision {label:3}: {row['ms_per_step']:.3f} ms per step wall, "
                      f"{row['cpu_ms_per_step']:.3f} CPU ms (compile {compile_s:.1f} s, template {row['template_nodes']} nodes / {row['template_geoms']} geoms)", flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", default="overlaps,cull,cost-c,mjx")
    p.add_argument("--envs", default="flat,hills")
    p.add_argument("--n", type=int, default=2000, help="bodies per size range in the overlap count")
    p.add_argument("--bodies", type=int, default=16)
    p.add_argument("--from-json", help="bench_evolved_fidelity.py output: use its fittest individuals (by reference)")
    p.add_argument("--cull-duration", type=float, default=10.0)
    p.add_argument("--preset", default=C.DEFAULT_PHYSICS)
    p.add_argument("--cost-presets", default=f"reference,{C.DEFAULT_PHYSICS}")
    p.add_argument("--cost-bodies", type=int, default=8)
    p.add_argument("--batches", default="8")
    p.add_argument("--duration", type=float, default=1.0, help="simulated seconds per MJX rollout")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "self-collision-cpu.json")
    a = p.parse_args()
    only = a.only.split(",")
    result = {"bench": "self_collision", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": f"{platform.node()} {platform.machine()}",
              "command": " ".join(sys.argv)}
    sections = {"overlaps": lambda: overlaps(a.n, a.seed), "cull": lambda: cull(a), "cost-c": lambda: cost_c(a), "mjx": lambda: mjx_cost(a)}
    for name in only:
        result[name] = sections[name]()
        write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
