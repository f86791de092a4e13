"""python -m mjxevo.run: evolve bodies that learn to walk (the study's main job).

    python -m mjxevo.run --env hills --budget 30
    python -m mjxevo.run --env flat --budget 1 --seeds 0-4 --controllers 1,4,8 --out runs/flat-b1
    python -m mjxevo.run --out runs/flat-b1 --resume         # after a crash or kill -9

Each run (one seed x one controller count) writes ``OUT/c{C}-s{SEED}/run.sqlite`` (every
body ever evaluated, every generation's population; see mjxevo.store) and an orbax
checkpoint of its array state.  Runs of one invocation advance in lockstep and share
every batched rollout.  A run is determined by its config and seed: the EA's random
numbers for generation g come from (seed, g), each body's learning key from
(seed, g, index), so a resumed run equals an uninterrupted one.
"""
# The command line of a run: its parser (the docstring above is its --help), `main`, and
# the summary it prints at the end.  The rooms it calls: mjxevo.run.config (flags and
# file), .resume, .group (the lockstep loop).

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.run.config import EXIT_USAGE, UsageError, configs_from_args
from mjxevo.run.group import run_group
from mjxevo.run.resume import resume_configs, resume_groups
from mjxevo.run.state import RunState, check_folder
from mjxevo.sim import BACKENDS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mjxevo.run", description=__doc__, epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="TOML file with [body] [terrain] [learn] [evolve] [control] [fitness] tables and top-level keys named like the flags (population = 10); a flag given on the command line overrides the file")
    p.add_argument("--env", help=f"terrain: {', '.join(C.TERRAINS)} (default flat)")
    p.add_argument("--budget", type=int, help="evaluations per body's learning: 1, 30, 50, ... (default 30)")
    p.add_argument("--controllers", help="parameter sets per body, 1..8; a list like 1,4,8 batches several runs (default 1)")
    p.add_argument("--seed", type=int, help="seed of a single run (default 0)")
    p.add_argument("--seeds", help="several runs batched in one process, e.g. 0-4 or 0,3,7")
    p.add_argument("--generations", type=int, help="generations after the initial population (default 9995 for budget 1, else 495)")
    p.add_argument("--population", type=int, help="population size (default 50)")
    p.add_argument("--offspring", type=int, help="offspring per generation, even (default 10)")
    p.add_argument("--learner", help=f"lifetime learner: {', '.join(C.LEARNERS)} (default bo)")
    p.add_argument("--lamarckian", action="store_true", default=None, help="write learned controllers back into the genotype")
    p.add_argument("--backend", help=f"simulator: {', '.join(BACKENDS)} (default auto: the one this machine measures fastest for the batch at the start; mujoco without a GPU)")
    p.add_argument("--gpu-share", type=float, help="with --backend hybrid: the share of each step's bodies on MuJoCo Warp, the rest on MuJoCo C (default: calibrated at the start and stored)")
    p.add_argument("--gpu-determinism", help=f"MuJoCo Warp on a GPU: {', '.join(C.GPU_DETERMINISM)}: on, two runs of the same config are equal bit for bit; off, faster, and they part in the last digits (default {C.DEFAULT_GPU_DETERMINISM}; stored with the run; MuJoCo C ignores it)")
    p.add_argument("--physics", help=f"physics preset: {_presets_help()} (default {C.DEFAULT_PHYSICS})")
    p.add_argument("--hill-height", type=float, help="override the hills' height in m (paper 0.35; the authors' run simulated 0.1225)")
    p.add_argument("--max-modules", type=int, help="maximum body size, core included (default 30)")
    p.add_argument("--duration", type=float, help="simulated seconds per evaluation (default 30)")
    p.add_argument("--audit", help="on or off: at the end of a run, re-score its final top 10 under the reference physics and under its own physics with the spawn moved 1e-6 m (mjxevo.audit; default on)")
    p.add_argument("--workers", type=int, help="CPU worker processes for the mujoco backend (default: all cores)")
    p.add_argument("--devices", type=int, help="accelerators the MJX batch is sharded over (default: all local ones)")
    p.add_argument("--out", type=Path, default=Path("runs/default"), help="output folder (default runs/default)")
    p.add_argument("--resume", action="store_true", help="continue the runs in --out from their last complete generation, with their stored config (flags are not needed; any given must agree with it, except a larger --generations)")
    p.add_argument("--quiet", action="store_true", help="no progress display and no summary at the end (errors only)")
    return p


_EPILOG = """\
Config file and flags: a top-level key of a --config file is the flag's name (hill_height =
0.2 for --hill-height 0.2); a table key sets the same value in place ([evolve] population =
10 is population = 10).  Where the file gives both, they must agree.  A flag on the command
line overrides the file (a note says so).  Every value is checked (type, range, allowed
values) before anything is written; a wrong one is a one-line error and exit code 2.

--resume: `--resume --out DIR` continues every run in DIR with its stored config; --seed,
--seeds and --controllers pick some of them; any other flag must agree with the stored
config (all differences are listed), except a larger --generations, which extends a run.
--resume never starts a run, and refuses runs started on another mujoco or mujoco-mjx
version than this Python has (stored in each database).
"""


def _presets_help() -> str:
    return ", ".join(f"{name} ({p.timestep * 1000:g} ms {p.integrator}, {p.iterations} solver iterations)" for name, p in C.PHYSICS_PRESETS.items())


def summary_lines(runs: list[RunState], out: Path) -> list[str]:
    """What a run leaves: per run its best body (in m) and database; then the next commands."""
    from mjxevo.analysis.data import best_individual, load_run  # SciPy (via mjxevo.analysis, ~1 s): loaded late on purpose, only for the summary

    lines, best_run, best_fit = [], None, -np.inf
    for r in runs:
        data = load_run(r.folder)
        best = best_individual(data) if data is not None else None
        if best is None:
            lines.append(f"{r.cfg.name}: no generation completed; database {r.db_path}")
            continue
        final_mean = float(data.gens["mean_fitness"][-1])
        lines.append(f"{r.cfg.name}: {r.next_generation} generations, {r.bodies:,} bodies, {r.evaluations:,} evaluations; "
                     f"best body walked {best['fitness']:.3f} m (individual {best['individual_id']}, generation {best['generation']}), "
                     f"final population mean {final_mean:.3f} m")
        lines.append(f"  database: {r.db_path}")
        if best["fitness"] > best_fit:
            best_run, best_fit = r, best["fitness"]
    if best_run is not None:
        lines.append(f"next: python -m mjxevo.report {out} --out {out / 'report'}    # figures, report.md")
        lines.append(f"      python -m mjxevo.render {best_run.folder} --best --out best.mp4 --png best.png    # video of the best body")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    runs: list[RunState] = []
    try:
        check_folder(a.out, "--out")
        if a.resume:
            configs, host = resume_configs(a)
            groups = resume_groups(configs)
        else:
            runs_cfg, host = configs_from_args(a)
            groups = [runs_cfg]
        for group in groups:
            runs += run_group(group, a.out, a.resume, host["workers"], a.quiet, host["devices"])
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\ninterrupted: every completed generation is saved; continue with: python -m mjxevo.run --out {a.out} --resume", file=sys.stderr)
        return 130
    if not a.quiet:
        for line in summary_lines(runs, a.out):
            print(line, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
