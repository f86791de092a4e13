"""What template classes cost (issue 29 item 3): a study's real bodies in one template
against several tight ones run side by side, against the same bodies raw.

Bodies: the first --worlds initial bodies of a study (default paper.toml: 750 flat, 150
hills for 900), each with its own random controller.  Schemes:

  one       today's template: every body in one template, flat worlds carrying the hills'
            ridges parked (headroom and look-ahead as the backend grows it);
  terrain   one template per terrain (no parked ridges);
  classes   one tight template per `class_key` (terrain x size bins);
  nodes     one tight template per terrain x cluster count only;
  sizesK    one tight template per terrain x K bins of cluster count (each terrain's bodies
            cut at the quantiles of their cluster counts, equal counts in one bin): 2K
            templates, few enough to compile in a call (~30 s each on an H200);
  lanesK    today's template, the worlds dealt round-robin into K programs of it (K lanes,
            e.g. lanes4) launched together: each lane's solver loop ends with its own slowest
            world (a batch of distinct gaits loops ~4.9 Newton iterations a step where a lone
            body loops ~1.4; K lanes of it ~4.3 at K = 4, ~3.6 at K = 16, MuJoCo C);
  SCHEME:BP the scheme with MuJoCo Warp's broadphase BP (nxn, sap_tile, sap_segmented; nxn_full:
            NXN over every pair its filter keeps, not cut to the pairs the batch can collide).

--max-contacts N sizes every program's buffers for N contacts a world instead of the physics'
32 (njmax = 4 N + joints + dofs rows: the solver's row kernels launch over worlds x njmax);
the rollouts count the worlds whose buffers overflowed (contacts dropped: the physics changed).

Per scheme: geoms, dofs and NXN broadphase pairs per world, summed over the worlds, against
the bodies' own compiled models (raw); with --rollout, the whole --duration rollout of
every class launched together (`warp_backend.launch_together`: one stream per program)
and, with --sequential, one class after another; wall and device time (CUDA events).
``raw-median``: the median body in every world, its own model, one controller in every
world (the raw-body baseline the issue compares a step with: its worlds are identical, so
its solver loop ends when that one gait's does); ``raw-distinct``: the same body with the
batch's distinct controllers (what a step of one body's BO candidates costs: its solver
waits for the slowest gait, as a study's step does); ``raw-largest``: the body with the most
dofs in every world, distinct controllers (a batch that holds this body waits for its
deepest kinematic chain and widest solve at every step, whatever template hosts it).

    python bench/bench_classes.py --worlds 900 --out bench/classes-cpu.json              # sizes only (CPU)
    python bench/bench_classes.py --worlds 900 --rollout --sequential --out classes.json  # on a GPU

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import bisect
import time
from datetime import date
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402

SCHEMES = ("one", "terrain", "nodes", "classes")


def scheme_count(scheme: str, prefix: str) -> int:
    """K of a scheme named ``prefix`` + K (``sizesK``, ``lanesK``; 0 for any other)."""
    k = scheme.removeprefix(prefix)
    return int(k) if scheme.startswith(prefix) and k.isdigit() else 0


def sizes_of(scheme: str) -> int:
    return scheme_count(scheme, "sizes")


def lanes_of(scheme: str) -> int:
    return scheme_count(scheme, "lanes")


def size_bins(counts: list[int], k: int) -> dict[int, int]:
    """Cluster count -> bin (0..k-1): cuts at the k-quantiles of ``counts``, a count never split."""
    values = np.sort(np.asarray(counts))
    cuts = sorted({int(values[min(len(values) - 1, (len(values) * j) // k)]) for j in range(1, k)})
    return {c: int(np.searchsorted(cuts, c, side="right")) for c in set(counts)}


# A template class holds the bodies of one terrain and one size, in a template of its own; a
# body's class is a function of its tree and terrain alone (measured here, not shipped: one
# template stays the backends' choice, bench/RESULTS.md).  Upper bounds (inclusive) of the size bins: clusters in a body's tree (core + hinges) and
# geoms of its robot.  Bodies above the last bound share the last class.  Measured on
# paper.toml's first 900 initial bodies: see bench/RESULTS.md.
NODE_BINS = (2, 3, 4, 5, 6, 7, 8, 10, 12, 16, 22)
GEOM_BINS = (8, 11, 14, 18, 24, 32, 48)


def class_key(tree, terrain, node_bins=NODE_BINS, geom_bins=GEOM_BINS) -> tuple:
    """The class of a body with this cluster tree on ``terrain``: (terrain, size bins)."""
    nodes, geoms = len(tree.parents), int(sum(tree.geoms))
    return (terrain, bisect.bisect_left(node_bins, nodes), bisect.bisect_left(geom_bins, geoms) if geom_bins else 0)


def nxn_pairs(m) -> int:
    """Geom pairs MuJoCo Warp's NXN broadphase tests in every world of an MjModel (its
    `nxn_geom_pair_filtered`: contype/conaffinity, same weld body, welded parent and child,
    two dof-less bodies and excluded body pairs are dropped), from the MjModel alone."""
    g1, g2 = np.triu_indices(m.ngeom, k=1)
    weld = m.body_weldid
    w1, w2 = weld[m.geom_bodyid[g1]], weld[m.geom_bodyid[g2]]
    wp1, wp2 = weld[m.body_parentid[w1]], weld[m.body_parentid[w2]]
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    mask = ((m.geom_contype[g1] & m.geom_conaffinity[g2]) | (m.geom_contype[g2] & m.geom_conaffinity[g1])) != 0
    same = w1 == w2
    no_dofs = (m.body_dofnum[w1] == 0) & (m.body_dofnum[w2] == 0)
    parent_child = filterparent & (w1 != 0) & (w2 != 0) & ((w1 == wp2) | (w2 == wp1))
    exclude = np.isin((m.geom_bodyid[g1].astype(np.int64) << 16) + m.geom_bodyid[g2], m.exclude_signature)
    if m.npair:  # explicit <pair>s join the list whatever the filter says; no body of ours has any
        raise NotImplementedError("nxn_pairs: a model with explicit contact pairs")
    return int(np.count_nonzero(mask & ~same & ~no_dofs & ~parent_child & ~exclude))


def study_bodies(study: Path, n: int):
    import bench_stream as BS

    configs = BS.plan(study, None, 30.0, "mujoco")
    pairs = [(c, b) for c in configs for b in BS.initial_bodies(c)]
    return pairs[:n]


def partition(scheme: str, pairs) -> dict:
    from mjxevo.body.terrain import is_flat
    from mjxevo.sim.templates import template as tmpl

    out: dict = {}
    trees = [tmpl.body_cluster_tree(body) for _, body in pairs]
    if sizes_of(scheme):
        bins = {t: size_bins([len(trees[i].parents) for i, (c, _) in enumerate(pairs) if c.terrain == t], sizes_of(scheme))
                for t in {c.terrain for c, _ in pairs}}
    for i, (cfg, body) in enumerate(pairs):
        tree = trees[i]
        if sizes_of(scheme):
            key = (cfg.terrain, bins[cfg.terrain][len(tree.parents)])
        elif scheme == "one":
            key = ("all",)
        elif lanes_of(scheme):
            key = ("lane", i % lanes_of(scheme))
        elif scheme == "terrain":
            key = (cfg.terrain,)
        elif scheme == "nodes":
            key = class_key(tree, cfg.terrain, geom_bins=())
        else:
            key = class_key(tree, cfg.terrain)
        out.setdefault(key, []).append(i)
    return out


def with_capacity(physics, max_contacts: int | None):
    """The physics with its buffers sized for ``max_contacts`` contacts a world (None: as it is)."""
    return physics if max_contacts is None else dataclasses.replace(physics, max_contacts=max_contacts)


def compile_raw(pairs) -> list:
    """Each body's own compiled MjModel (on its terrain)."""
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.run.backends import sim_settings

    out = []
    for c, b in pairs:
        s = sim_settings(c)
        out.append(mujoco.MjModel.from_xml_string(body_to_mjcf(b, s.body, s.terrain, s.physics, s.fitness.spawn_clearance)))
    return out


def median_raw(pairs, models, device, max_contacts: int | None = None, largest: bool = False):
    """The raw-body baseline: the median body (by geoms; ``largest``: the one with the most
    dofs) in every world, its own model.  Returns (its index in ``pairs``, the simulator, the batch)."""
    from mjxevo.run.backends import sim_settings
    from mjxevo.sim.backends.warp_backend import WarpSimulator

    if largest:  # the most dofs (then geoms): the deepest, widest world a batch of these bodies holds
        k = max(range(len(models)), key=lambda i: (models[i].nv, models[i].ngeom))
    else:
        k = int(np.argsort([m.ngeom for m in models])[len(models) // 2])
    c, b = pairs[k]
    s = sim_settings(c)
    sim = WarpSimulator(s.body, s.terrain, with_capacity(s.physics, max_contacts), s.control, s.fitness, len(pairs), device=device,
                        geom_headroom=0, lookahead_adds=0)
    sim.fit([b])
    return k, sim, sim.stack([b] * len(pairs))


def make_sims(scheme: str, pairs, classes: dict, device, ticks: int | None = None, broadphase: str | None = None,
              max_contacts: int | None = None):
    """One WarpSimulator per class, fitted to its bodies, with its batch written (a lane's
    simulator is fitted to every body, so that all lanes share today's one template)."""
    from mjxevo.body.terrain import has_ridges
    from mjxevo.run.backends import sim_settings
    from mjxevo.sim.backends.warp_backend import WarpSimulator

    hills = next((c.terrain for c, _ in pairs if has_ridges(c.terrain)), None)
    sims = []
    whole = scheme == "one" or lanes_of(scheme)  # today's one template, fitted to every body
    for key, members in classes.items():
        cfg = pairs[members[0]][0]
        s = sim_settings(cfg)
        if whole:
            kwargs = dict(world=hills) if hills is not None else {}
            terrain = hills if hills is not None else cfg.terrain
        else:
            kwargs = dict(geom_headroom=0, lookahead_adds=0)
            terrain = cfg.terrain
        full = broadphase == "nxn_full"  # every pair MuJoCo Warp's filter keeps (the list before it was cut to the batch's)
        sim = WarpSimulator(s.body, terrain, with_capacity(s.physics, max_contacts), s.control, s.fitness, len(members), device=device,
                            ticks_per_graph=ticks, broadphase="nxn" if full else broadphase, cut_pairs=not full, **kwargs)
        bodies = [pairs[i][1] for i in (range(len(pairs)) if whole else members)]
        sim.fit(bodies, bodies if whole else ())
        by_terrain: dict = {}
        for i in members:
            by_terrain.setdefault(pairs[i][0].terrain, []).append(i)
        order = [i for t in by_terrain for i in by_terrain[t]]
        parts = [sim.host_batch([pairs[i][1] for i in by_terrain[t]], t) for t in by_terrain]
        sims.append((key, sim, sim.device_batch(parts, len(members)), order))
    return sims


def sizes(sims, pairs, raw_models) -> dict:
    tot = np.zeros(3)
    for key, sim, batch, order in sims:
        m = sim.written_model(pairs[order[0]][1], pairs[order[0]][0].terrain)[0]
        tot += len(order) * np.array([m.ngeom, m.nv, nxn_pairs(m)])
    raw = np.array([[m.ngeom, m.nv, nxn_pairs(m)] for m in raw_models], float).sum(0)
    return dict(classes=len(sims), geoms=tot[0] / len(raw_models), dofs=tot[1] / len(raw_models), pairs=tot[2] / len(raw_models),
                ratio_geoms=tot[0] / raw[0], ratio_dofs=tot[1] / raw[1], ratio_pairs=tot[2] / raw[2])


def rollout(sims, learned, reps: int, sequential: bool) -> dict:
    from mjxevo.sim.backends.warp_backend import launch_together

    jobs = [(sim, batch, learned[order]) for _, sim, batch, order in sims]

    def together():
        t0 = time.perf_counter()
        launched = launch_together(jobs)
        t1 = time.perf_counter()
        for (sim, _, _), job in zip(jobs, launched):
            sim.collect(job)
        return time.perf_counter() - t0, t1 - t0, max(j.seconds or 0 for j in launched), sum(j.load_seconds for j in launched)

    t0 = time.perf_counter()
    together()  # builds every program (captures)
    first = time.perf_counter() - t0
    runs = [together() for _ in range(reps)]
    best = min(runs)
    launched_pairs = [next(iter(sim._programs.values())).pairs for _, sim, _, _ in sims]  # NXN pairs each program's worlds test
    out = dict(first_s=first, wall_s=best[0], launch_host_s=best[1], device_max_s=best[2], load_s=best[3],
               launched_pairs=sum((p.capacity if p is not None else 0) * len(order) for p, (_, _, _, order) in zip(launched_pairs, sims)) / sum(len(o) for *_, o in sims),
               overflowed_worlds=int(sum(np.count_nonzero(sim.last_overflow) for _, sim, _, _ in sims)))
    if sequential:  # one class after another, each alone: which class holds a step that runs them together
        walls, alone = [], [np.inf] * len(jobs)
        for _ in range(reps):
            t0 = time.perf_counter()
            for k, (sim, batch, x) in enumerate(jobs):
                t1 = time.perf_counter()
                sim.rollout(batch, x)
                alone[k] = min(alone[k], time.perf_counter() - t1)
            walls.append(time.perf_counter() - t0)
        out["sequential_s"] = min(walls)
        out["alone"] = [dict(key=str(key)[:80], worlds=len(order), wall_s=t) for (key, _, _, order), t in zip(sims, alone)]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=ROOT / "experiments" / "paper.toml")
    p.add_argument("--worlds", type=int, default=900)
    p.add_argument("--schemes", default=",".join(SCHEMES))
    p.add_argument("--rollout", action="store_true", help="time the rollouts (a GPU)")
    p.add_argument("--sequential", action="store_true", help="also the classes one after another")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--ticks", default="", help="control ticks per captured graph, a list to compare (default: the simulator's)")
    p.add_argument("--device", default=None)
    p.add_argument("--max-contacts", type=int, default=None,
                   help="contacts a world may hold (MuJoCo Warp's njmax, naconmax: capacity fitted tighter; overflowed worlds are counted)")
    p.add_argument("--kernel-cache", default=None)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "classes-cpu.json")
    a = p.parse_args()
    import warp as wp

    if a.kernel_cache:
        wp.config.kernel_cache_dir = a.kernel_cache
    from mjxevo.sim.templates.template_host import TemplateHost  # noqa: F401  (mujoco before warp's device pick)

    pairs = study_bodies(a.study, a.worlds)
    pairs = [(dataclasses.replace(c, control=dataclasses.replace(c.control, duration=a.duration)), b) for c, b in pairs]
    raw_models = compile_raw(pairs)
    learned = np.random.default_rng(0).random((len(pairs), 40)).astype(np.float32)
    res = dict(bench="classes", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:], worlds=len(pairs), rows=[])
    table = Table([("scheme", 10, "s"), ("classes", 7, "d"), ("geoms", 7, ".1f"), ("dofs", 6, ".1f"), ("pairs", 7, ".0f"),
                   ("x geoms", 7, ".2f"), ("x dofs", 7, ".2f"), ("x pairs", 7, ".2f"), ("wall s", 8, ".3f"), ("device s", 8, ".3f"),
                   ("seq s", 8, ".3f")])
    table.print_header()
    for name, ticks in [(s, t) for s in a.schemes.split(",") for t in ([int(t) for t in a.ticks.split(",")] if a.ticks else [None])]:
        scheme, _, broadphase = name.partition(":")
        classes = partition(scheme, pairs)
        t0 = time.perf_counter()
        sims = make_sims(scheme, pairs, classes, a.device, ticks, broadphase or None, a.max_contacts)
        row = dict(scheme=name, ticks_per_graph=sims[0][1].ticks_per_graph, prepare_s=time.perf_counter() - t0, **sizes(sims, pairs, raw_models),
                   class_sizes=sorted((len(m) for m in classes.values()), reverse=True))
        if a.rollout:
            row.update(rollout(sims, learned, a.reps, a.sequential))
        res["rows"].append(row)
        table.print_row(name, row["classes"], row["geoms"], row["dofs"], row["pairs"], row["ratio_geoms"], row["ratio_dofs"],
                        row["ratio_pairs"], row.get("wall_s", float("nan")), row.get("device_max_s", float("nan")), row.get("sequential_s", float("nan")))
        if "launched_pairs" in row:
            print(f"  {name}: NXN pairs tested a world {row['launched_pairs']:.0f} (the filter's {row['pairs']:.0f})", flush=True)
        write_json(a.out, res, default=str)
    if a.rollout:  # the raw-body baselines
        k, sim, batch = median_raw(pairs, raw_models, a.device, a.max_contacts)
        kl, sim_l, batch_l = median_raw(pairs, raw_models, a.device, a.max_contacts, largest=True)
        for scheme, k, sim, batch, x in (("raw-median", k, sim, batch, np.repeat(learned[k : k + 1], len(pairs), axis=0)),
                                         ("raw-distinct", k, sim, batch, learned), ("raw-largest", kl, sim_l, batch_l, learned)):
            c = pairs[k][0]
            t0 = time.perf_counter()
            sim.rollout(batch, x)
            first = time.perf_counter() - t0
            walls = []
            for _ in range(a.reps):
                t0 = time.perf_counter()
                sim.rollout(batch, x)
                walls.append(time.perf_counter() - t0)
            row = dict(scheme=scheme, env=c.terrain.name, geoms=raw_models[k].ngeom, dofs=raw_models[k].nv, first_s=first, wall_s=min(walls))
            res["rows"].append(row)
            print(f"{scheme} ({c.terrain.name}, {raw_models[k].ngeom} geoms, {raw_models[k].nv} dofs): {min(walls):.3f} s per rollout of {len(pairs)} worlds",
                  flush=True)
            write_json(a.out, res, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
