"""The room that decides and builds a run's or a study's simulators.

It decides which backend each run uses (`decide_backends`: as asked, as its database stores it
(`stored_decision`), or calibrated on this machine with the runs' own bodies: ``auto`` and the
hybrid split, measured by `mjxevo.sim.calibrate`), which runs share one backend and one template
world (`shared_backends`), and builds them (`build_backends`, each by `mjxevo.sim.make_backend`).
A lockstep group (`mjxevo.run.group`) calls `group_backend` once and a stream (`mjxevo.stream`)
calls `stream_backends` once: each decides, then builds, and hands back the decided configs (which
the caller's run folders store) with the backends.  Building is cheap (a template backend makes
its simulator at its first step), so a folder that refuses the decided config still fails fast.

It also keeps the backend's array state that a checkpoint stores, so that a resumed run
reproduces its results (`backend_state`, `restore_backend`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body
from mjxevo.body.terrain import has_ridges, is_flat, ridge_centres
from mjxevo.config import TerrainConfig
from mjxevo.evolve import initial_population
from mjxevo.run.config import RunConfig, UsageError
from mjxevo.run.generation import generation_rng
from mjxevo.run.state import stored_run
from mjxevo.sim.backends import make_backend
from mjxevo.sim.calibrate import Decision, Sample, calibrated, settled
from mjxevo.sim.interface import TEMPLATE_BACKENDS, SimSettings
from mjxevo.sim.templates.template import Template

# Template backends whose flat runs get a template of their own instead of the box hills'
# world with parked ridges (`shared_backends`).  None: measured on an H200 (2026-12-21,
# bench/RESULTS.md), a study whose flat and hills runs are two MuJoCo Warp backends steps in
# 10.3 s against 5.6 s in one template: the two backends' rollouts ran one after another.
OWN_FLAT_TEMPLATE: tuple[str, ...] = ()


def backend_state(backend, generation: int) -> dict:
    """Array state a resumed run needs to reproduce results: the MJX template."""
    state = {"generation": generation}
    sim = getattr(backend, "sim", None)
    if sim is not None and sim.template is not None:
        state.update(
            template_parents=np.array(sim.template.parents), template_slots=np.array(sim.template.geom_slots),
            tight_parents=np.array(sim._tight.parents), tight_slots=np.array(sim._tight.geom_slots),
            template_growths=sim.template_growths,
        )
    return state


def restore_backend(backend, state: dict | None) -> None:
    sim = getattr(backend, "sim", None)
    if sim is None or state is None or "template_parents" not in state:
        return
    sim.template = Template(tuple(int(v) for v in state["template_parents"]), tuple(int(v) for v in state["template_slots"]))
    sim._tight = Template(tuple(int(v) for v in state["tight_parents"]), tuple(int(v) for v in state["tight_slots"]))
    sim.template_growths = int(state["template_growths"])


def initial_bodies(cfg: RunConfig) -> list[Body]:
    """A run's generation-0 bodies (what `plan_generation` draws for it)."""
    return initial_population(generation_rng(cfg.seed, 0), cfg.evolve.population, cfg.body, cfg.control.n_controllers)


XLA_DETERMINISTIC = "--xla_gpu_deterministic_ops=true"


def deterministic_learners(configs: list[RunConfig]) -> None:
    """The learners' JAX computations on a GPU made run-to-run deterministic (XLA's deterministic
    ops: no float atomics in its reductions and scatters) when a run asks for determinism.  MuJoCo
    Warp's flags alone left BO runs of a study apart on the card (smoke.toml twice on an H100,
    2026-12-25: its B=1 runs, which learn nothing, equal; B=5 runs differing in a few samples:
    bench/RESULTS.md).  XLA reads its flags when JAX starts its backends, so this must run before
    anything asks JAX for a device; where JAX has started already, it warns instead."""
    if all(cfg.gpu_determinism == "off" for cfg in configs) or XLA_DETERMINISTIC.split("=")[0] in os.environ.get("XLA_FLAGS", ""):
        return
    if "jax" in sys.modules:
        try:
            from jax._src import xla_bridge  # JAX is loaded already here; its private flag is the only way to ask

            started = xla_bridge.backends_are_initialized()
        except (ImportError, AttributeError):
            started = True
        if started:
            warnings.warn(f"gpu_determinism: JAX started before {XLA_DETERMINISTIC} could be set; the learners on a GPU "
                          "may not repeat bit for bit (set XLA_FLAGS before starting)", RuntimeWarning, stacklevel=2)
            return
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {XLA_DETERMINISTIC}".strip()


def sim_settings(cfg: RunConfig) -> SimSettings:
    return SimSettings(cfg.body, cfg.terrain, C.physics_preset(cfg.physics), cfg.control, cfg.fitness, cfg.gpu_determinism)


def calibration_sample(configs: list[RunConfig], batch: int, handle_sizes: list[int]):
    """What a calibration times: the runs that would share the largest template backend,
    with their own terrains and initial bodies, at ``batch`` bodies per step."""
    members, shared, world = max(shared_backends(["hybrid"] * len(configs), [sim_settings(c) for c in configs]), key=lambda m: len(m[0]))
    return Sample(shared, world, [(configs[i].terrain, initial_bodies(configs[i])) for i in members], batch, handle_sizes)


def stored_decision(folders: list[Path]):
    """The backend (and gpu_share) the first of these run folders with a completed generation
    was simulated with, or None."""
    for folder in folders:
        if folder is not None and (folder / "run.sqlite").exists():
            st = stored_run(folder)
            if st.generations > 0 and st.config is not None:
                return Decision(st.config["backend"], st.config.get("gpu_share"))
    return None


def decide_backends(configs: list[RunConfig], folders: list[Path], batch: int, handle_sizes: list[int], cache_dir: Path | None,
                    workers: int | None = None, quiet: bool = True) -> list[RunConfig]:
    """Each config with its backend resolved (never auto; hybrid with its gpu_share), decided
    once per distinct request: as asked, as the runs' databases store it, or by calibrating
    this machine on the runs' own bodies (cached in ``cache_dir``); says which and why."""
    deterministic_learners(configs)
    out = list(configs)
    requests: dict[tuple, list[int]] = {}
    for i, cfg in enumerate(configs):
        requests.setdefault((cfg.backend, cfg.gpu_share), []).append(i)
    for (request, share), members in requests.items():
        try:
            d = settled(request, share, stored_decision([folders[i] for i in members]))
            if d is None:  # only then are the runs' bodies made
                d = calibrated(request, calibration_sample([configs[i] for i in members], batch, handle_sizes), cache_dir=cache_dir,
                               workers=workers, log=(lambda msg: None) if quiet else None)
        except ValueError as e:
            raise UsageError(str(e)) from None
        if d.reason and not quiet:
            shown = f"hybrid (gpu_share {d.gpu_share:g})" if d.backend == "hybrid" else d.backend
            print(f"--backend {request} -> {shown}: {d.reason}", file=sys.stderr)
        for i in members:
            out[i] = dataclasses.replace(configs[i], backend=d.backend, gpu_share=d.gpu_share)
    return out


# ---- which runs share a backend, and building them ----------------------------------------------


def _world_family(resolved: str, terrain: TerrainConfig):
    """Which terrains one backend can hold: MuJoCo C any (a model per body); a template
    backend (MJX, MuJoCo Warp) one world structure: flat ground, box hills with a given
    ridge count, or one heightfield."""
    if resolved not in TEMPLATE_BACKENDS:
        return None
    if is_flat(terrain):
        return "flat"
    return ("ridges", len(ridge_centres(terrain))) if has_ridges(terrain) else ("terrain", terrain)


def shared_backends(resolved: list[str], settings: list[SimSettings]) -> list[tuple[list[int], SimSettings, TerrainConfig | None]]:
    """Partition runs into sets that can share one backend, and so every rollout.

    Runs share when they differ at most in terrain and controller count (a body's learned
    vector is always D_MAX long): MuJoCo C builds each body on its own terrain; MJX (and
    the hybrid's GPU share) puts flat runs into the template world of box hills (ridges
    parked, `MjxSimulator.world`) when the study has such hills, since a template costs
    MJX a compile.  MuJoCo Warp does the same unless `OWN_FLAT_TEMPLATE` names it: two
    templates' rollouts alone run side by side on their own CUDA streams (12 % faster at 900
    worlds on MuJoCo Warp 4.2, bench_classes), but as two backends of a stream they run one
    after the other (the step 1.5x slower on an H100, 2026-12-25, bench/RESULTS.md).  Returns
    (run indices, settings of the backend, world).
    """
    families: dict[tuple, list[int]] = {}
    for i, (r, s) in enumerate(zip(resolved, settings)):
        common = (r, s.body, s.physics, dataclasses.replace(s.control, n_controllers=1), s.fitness, s.gpu_determinism)
        families.setdefault((common, _world_family(r, s.terrain)), []).append(i)

    def ridges(family) -> bool:
        return isinstance(family, tuple) and family[0] == "ridges"

    merged: dict[tuple, list[int]] = {}
    for (common, family), members in families.items():
        if family == "flat" and common[0] not in OWN_FLAT_TEMPLATE:  # flat MJX / hybrid runs join the first box-hills world of the same settings
            family = next((f for c, f in families if c == common and ridges(f)), family)
        merged.setdefault((common, family), []).extend(members)
    out = []
    for (_, family), members in merged.items():
        members = sorted(members)
        hilly = [i for i in members if _world_family(resolved[i], settings[i].terrain) == family]
        world = settings[hilly[0]].terrain if ridges(family) and len(hilly) < len(members) else None
        out.append((members, settings[hilly[0] if hilly else members[0]], world))
    return sorted(out, key=lambda t: t[0][0])


def stream_configs(configs: list[RunConfig], folders: list[Path] | None = None, cache_dir: Path | None = None,
                   workers: int | None = None, quiet: bool = True) -> list[RunConfig]:
    """`decide_backends` for a stream: ``auto`` and ``hybrid`` are decided for the stream's
    width (one generation of every run at once: the batch a stream step has) and its handles
    (each run's offspring), as the runs' databases store it or by a calibration cached in
    ``cache_dir``; says once which and why."""
    width = sum(cfg.evolve.offspring for cfg in configs)
    return decide_backends(configs, folders or [None] * len(configs), width, [cfg.evolve.offspring for cfg in configs],
                           cache_dir, workers, quiet)


def build_backends(configs: list[RunConfig], workers: int | None = None, devices: int | None = None,
                   quiet: bool = False, cache_dir: Path | None = None) -> list:
    """One backend per set of runs that can share rollouts (`shared_backends`); returns the
    backend of each run.  A backend's batch is the sum of its runs' offspring, i.e. one
    generation of every run at once; its largest rollout holds every run's initial
    population, so that generation 0's step is one rollout too.  Configs not yet resolved are
    resolved first (`stream_configs`)."""
    deterministic_learners(configs)
    if any(c.backend == "auto" or (c.backend == "hybrid" and c.gpu_share is None) for c in configs):
        configs = stream_configs(configs, cache_dir=cache_dir, workers=workers, quiet=quiet)
    settings = [sim_settings(c) for c in configs]
    of_run = [None] * len(configs)
    kinds: dict[tuple, list[int]] = {}  # runs of one backend and share
    for i, c in enumerate(configs):
        kinds.setdefault((c.backend, c.gpu_share), []).append(i)
    for (name, share), runs in kinds.items():
        for members, shared, world in shared_backends([name] * len(runs), [settings[i] for i in runs]):
            members = [runs[m] for m in members]
            capacity = sum(configs[i].evolve.offspring for i in members)
            # Generation 0's first step: every run's initial bodies, each with all its Latin-hypercube rows.
            largest = sum(max(configs[i].evolve.offspring, configs[i].evolve.population) * configs[i].learn.first_step_rows for i in members)
            try:
                backend = make_backend(name, shared, batch_size=capacity, workers=workers, devices=devices, world=world,
                                       gpu_share=share, handle_sizes=[configs[i].evolve.offspring for i in members],
                                       largest_step=largest)
            except ValueError as e:
                raise UsageError(str(e)) from None
            for i in members:
                of_run[i] = backend
    return of_run


def build_group_backend(cfg: RunConfig, batch_size: int, workers: int | None = None, devices: int | None = None):
    """The one backend of a lockstep group (`mjxevo.run.group`), built for its first run's
    settings (the group's runs differ at most in seed and controller count)."""
    try:
        return make_backend(cfg.backend, sim_settings(cfg), batch_size=batch_size, workers=workers, devices=devices, gpu_share=cfg.gpu_share)
    except ValueError as e:
        raise UsageError(str(e)) from None


# ---- the two entry points: decide, then build, in one call ----------------------------------------


def stream_backends(configs: list[RunConfig], folders: list[Path], cache_dir: Path | None = None, workers: int | None = None,
                    devices: int | None = None, quiet: bool = True) -> tuple[list[RunConfig], list]:
    """A stream's simulators: each run's config with its backend decided (`stream_configs`)
    and the backend of each run (`build_backends`)."""
    resolved = stream_configs(configs, folders, cache_dir, workers, quiet)
    return resolved, build_backends(resolved, workers, devices, quiet, cache_dir)


def group_backend(configs: list[RunConfig], folders: list[Path], batch_size: int, cache_dir: Path | None = None,
                  workers: int | None = None, devices: int | None = None, quiet: bool = True) -> tuple[list[RunConfig], object]:
    """A lockstep group's simulator: its runs' configs with the backend decided for the group's
    batch (`decide_backends`) and the one backend they share (`build_group_backend`)."""
    resolved = decide_backends(configs, folders, batch_size, [batch_size], cache_dir, workers, quiet)
    return resolved, build_group_backend(resolved[0], batch_size, workers, devices)
