"""Where one steady step of a study goes (issue 29 item 1), measured on the study itself.

Runs the stream of --study (default bench/paper-steady.toml: paper.toml with population 10,
so every step holds the steady 900 bodies: 90 runs in flight, 10 bodies each, 30-s
evaluations) for --steps steps in this process and, per step after the first (which
compiles), splits its wall time into:

  rollout   device time of the rollouts (CUDA events around the graphs);
  load      device time of loading the rows (MuJoCo Warp: assign + set_const);
  learn     the learners (BO tell/propose) on the critical path (waiting for proposals,
            dispatching tells);
  host      planning, preparing, committing on the critical path;
  idle      the rest: the device waiting between launches (wall - rollout - load).

Then the same batch's graphs replayed alone (kernel time: every program of the last step
launched together again), and the raw-body baseline: the last step's median body in as many
worlds as the step had, in its own model, one controller in every world (the issue's "raw
rollout": its worlds are identical, so its solver loop ends with that one gait), and
``raw_distinct``: that body with the step's distinct controllers (its solver loop waits for
the slowest of 900 gaits, as the step's does: on MuJoCo C a batch of distinct gaits of one
body loops ~4.7 Newton iterations a step, of the study's mixed bodies ~4.9, one gait ~1.5),
and ``raw_largest``: the live body with the most hinges, the same controllers (a lower bound
on any batch that holds it: each step waits for its deepest chain and its widest solve).

    python bench/bench_gpu_step.py --steps 6 --out step.json      # on a GPU (kind of the machine in the JSON)

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", type=Path, default=ROOT / "bench" / "paper-steady.toml")
    p.add_argument("--backend", default="warp")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--duration", type=float, default=None, help="s per evaluation (default: the study's)")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--no-raw", action="store_true", help="skip the raw-body baseline")
    p.add_argument("--own-flat", action="store_true", help="MuJoCo Warp's flat runs in a template (a backend) of their own")
    p.add_argument("--ticks", type=int, default=None, help="control ticks per captured graph (default: the simulator's)")
    p.add_argument("--iterations", type=int, default=None,
                   help="cap the study's Newton loop at this many iterations (a preset NAME-itK registered here; the raw baseline too)")
    p.add_argument("--gpu-determinism", default=None, help="the study's gpu_determinism (off, on, all; default: the study's)")
    p.add_argument("--determinism-check", type=int, default=0, metavar="K",
                   help="after the replay: the step's programs launched K more times (fitness equal bit for bit?) and "
                        "where one physics step from the same state first differs (bench/determinism_probe.py)")
    p.add_argument("--kernel-cache", default=None)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "gpu-step.json")
    a = p.parse_args()
    if a.kernel_cache:
        import warp as wp

        wp.config.kernel_cache_dir = a.kernel_cache
    if a.own_flat or a.ticks:
        import mjxevo.run.backends as SIM
        from mjxevo.sim.backends import warp_backend as WB

        SIM.OWN_FLAT_TEMPLATE = ("warp",) if a.own_flat else ()
        WB.TICKS_PER_GRAPH = a.ticks or WB.TICKS_PER_GRAPH
    from mjxevo.run.state import RunState
    from mjxevo.stream import Stream, StreamRun, Writer, make_stream_backends
    from mjxevo.study_plan import load_study, plan_study

    data = load_study(a.study)
    data["backend"] = a.backend
    if a.iterations is not None:  # bench_iteration_cap.py screens such a cap on evolved gaits
        from mjxevo import config as C

        base = C.PHYSICS_PRESETS[data.get("physics", C.DEFAULT_PHYSICS)]
        name = f"{base.name}-it{a.iterations}"
        C.PHYSICS_PRESETS.setdefault(name, dataclasses.replace(base, name=name, iterations=a.iterations))
        data["physics"] = name
    if a.duration is not None:
        data["duration"] = a.duration
    if a.gpu_determinism is not None:
        data["gpu_determinism"] = a.gpu_determinism
    configs = [cfg for g in plan_study(data, str(a.study)) for cfg in g.runs]
    work = Path(tempfile.mkdtemp(prefix="gpu-step-"))
    t0 = time.perf_counter()
    states = [RunState(cfg, work / f"{k:03d}-{cfg.name}", False, cfg.backend) for k, cfg in enumerate(configs)]
    backends = make_stream_backends([s.cfg for s in states], a.workers, quiet=True)
    recorded: dict = {}
    if a.backend == "warp":  # remember each simulator's last launch, to replay the step's graphs alone
        from mjxevo.sim.backends import warp_backend as WB

        launch = WB.launch_together

        def remembering(jobs, record=False):
            for sim, batch, learned in jobs:
                recorded[id(sim)] = (sim, batch, learned)
            return launch(jobs, record)

        WB.launch_together = remembering
    writer = Writer()
    stream = Stream([StreamRun(s, b) for s, b in zip(states, backends)], None, writer)
    setup = time.perf_counter() - t0
    res = dict(bench="gpu_step", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:], study=str(a.study),
               runs=len(configs), setup_s=setup, gpu_determinism=configs[0].gpu_determinism, steps=[])
    table = Table([("step", 4, "d"), ("bodies", 6, "d"), ("wall s", 7, ".2f"), ("rollout", 7, ".2f"), ("load", 6, ".2f"),
                   ("learn", 6, ".2f"), ("host", 6, ".2f"), ("idle", 6, ".2f"), ("busy %", 6, ".0f")])
    table.print_header()
    for k in range(a.steps):
        before = dict(stream.seconds), stream.device_seconds, stream.load_seconds
        t = time.perf_counter()
        if not stream.step():
            break
        wall = time.perf_counter() - t
        spent = {key: stream.seconds[key] - before[0][key] for key in stream.seconds}
        rollout, load = stream.device_seconds - before[1], stream.load_seconds - before[2]
        host = spent["plan"] + spent["prepare"] + spent["commit"]
        row = dict(step=k + 1, bodies=stream.last_rows, wall_s=wall, rollout_s=rollout, load_s=load, learn_s=spent["learn"], host_s=host,
                   beside_s=spent["beside"], idle_s=max(0.0, wall - rollout - load), seconds=spent)
        res["steps"].append(row)
        table.print_row(k + 1, row["bodies"], wall, rollout, load, row["learn_s"], host, row["idle_s"], 100 * (rollout + load) / wall)
        write_json(a.out, res)
    if recorded:
        from mjxevo.sim.backends.warp_backend import launch_together

        jobs = list(recorded.values())
        walls = []
        for _ in range(2):
            t = time.perf_counter()
            launched = launch_together(jobs)
            for (sim, _, _), job in zip(jobs, launched):
                sim.collect(job)
            walls.append(time.perf_counter() - t)
        res["replay"] = dict(programs=len(jobs), worlds=[len(b.set_slot) for _, b, _ in jobs], wall_s=min(walls),
                             device_s=max(j.seconds or 0.0 for j in launched))
        print(f"replay of the last step's {len(jobs)} programs ({res['replay']['worlds']} worlds): {min(walls):.3f} s", flush=True)
        write_json(a.out, res)
        if a.determinism_check:
            from determinism_probe import replay_equal, stage_probe

            res["determinism"] = replay_equal(jobs, a.determinism_check + 1)
            print(f"determinism ({configs[0].gpu_determinism}): {res['determinism']}", flush=True)
            write_json(a.out, res)
            biggest = max(jobs, key=lambda j: len(j[1].set_slot))
            res["stage_probe"] = stage_probe(biggest[0].program(biggest[1].template, len(biggest[1].set_slot)), pairs=a.determinism_check)
            print(f"stage probe: first differing stage {res['stage_probe']['first_differing_stage']}: {res['stage_probe']['differing']}", flush=True)
            write_json(a.out, res)
        if not a.no_raw:
            from mjxevo.sim.backends.warp_backend import WarpSimulator

            sim0, batch0, learned0 = max(jobs, key=lambda j: len(j[1].set_slot))
            live = [m.body for r in stream.runs if r.backend.sim is sim0 for m in r.state.population]
            body = sorted(live, key=lambda b: b.n_modules)[len(live) // 2]
            worlds = sum(len(b.set_slot) for _, b, _ in jobs)
            def raw_rollout(b, x) -> float:
                """Seconds of a rollout of body ``b`` alone in every world, its own model (after one that builds it)."""
                raw = WarpSimulator(sim0.body_cfg, sim0.terrain, sim0.physics, sim0.control, sim0.fitness, worlds,
                                    geom_headroom=0, lookahead_adds=0, determinism=sim0.determinism)
                raw.fit([b])
                rb = raw.stack([b] * worlds)
                raw.rollout(rb, x)
                t = time.perf_counter()
                raw.rollout(rb, x)
                return time.perf_counter() - t

            x = np.repeat(np.asarray(learned0[:1]), worlds, axis=0)
            res["raw"] = dict(worlds=worlds, terrain=sim0.terrain.name, wall_s=raw_rollout(body, x))
            print(f"raw: the median live body of the largest program in {worlds} worlds: {res['raw']['wall_s']:.3f} s", flush=True)
            # The same body with the step's distinct controllers: its worlds no longer move alike, so its
            # solver loop waits for the slowest gait, as a study's step (and a BO step of one body) does.
            # (every program's controllers: with several templates, --own-flat, the step's worlds are theirs together)
            xd = np.concatenate([np.asarray(learned, np.float32) for _, _, learned in jobs])[:worlds]
            res["raw_distinct"] = dict(worlds=worlds, terrain=sim0.terrain.name, wall_s=raw_rollout(body, xd))
            print(f"raw-distinct: that body with the step's {worlds} distinct controllers: {res['raw_distinct']['wall_s']:.3f} s", flush=True)
            write_json(a.out, res)
            # The live body with the most hinges, distinct controllers: every step of a batch that holds it
            # waits for its deepest chain and widest solve, whatever template (or templates) host the batch.
            from mjxevo.sim.templates.template import body_cluster_tree

            everyone = [m.body for r in stream.runs for m in r.state.population]  # of every template
            big = max(everyone, key=lambda b: (len(body_cluster_tree(b).parents), b.n_modules))
            res["raw_largest"] = dict(worlds=worlds, terrain=sim0.terrain.name, hinges=len(body_cluster_tree(big).parents) - 1,
                                      modules=big.n_modules, wall_s=raw_rollout(big, xd))
            print(f"raw-largest: the live body with the most hinges ({res['raw_largest']['hinges']}) with those controllers: "
                  f"{res['raw_largest']['wall_s']:.3f} s", flush=True)
            write_json(a.out, res)
    steady = res["steps"][1:]
    if steady:
        mean = {k: float(np.mean([s[k] for s in steady])) for k in ("wall_s", "rollout_s", "load_s", "learn_s", "host_s", "idle_s")}
        res["steady_mean"] = mean
        print("steady mean: " + ", ".join(f"{k} {v:.3f}" for k, v in mean.items()), flush=True)
        write_json(a.out, res)
    writer.close()
    for b in {id(b): b for b in backends}.values():
        b.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
