"""A run's simulator: which backend it uses (as asked, as its database stores it, or
calibrated on this machine with the run's own bodies: mjxevo.sim.calibrate), and the
backend's array state that a checkpoint keeps so that a resumed run reproduces its results.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body
from mjxevo.run.config import RunConfig, UsageError
from mjxevo.run.generation import generation_rng
from mjxevo.run.state import stored_run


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
    from mjxevo.sim.template import Template

    sim.template = Template(tuple(int(v) for v in state["template_parents"]), tuple(int(v) for v in state["template_slots"]))
    sim._tight = Template(tuple(int(v) for v in state["tight_parents"]), tuple(int(v) for v in state["tight_slots"]))
    sim.template_growths = int(state["template_growths"])


def initial_bodies(cfg: RunConfig) -> list[Body]:
    """A run's generation-0 bodies (what `plan_generation` draws for it)."""
    from mjxevo.evolve import initial_population

    return initial_population(generation_rng(cfg.seed, 0), cfg.evolve.population, cfg.body, cfg.control.n_controllers)


def sim_settings(cfg: RunConfig):
    from mjxevo.sim import SimSettings

    return SimSettings(cfg.body, cfg.terrain, C.physics_preset(cfg.physics), cfg.control, cfg.fitness)


def calibration_sample(configs: list[RunConfig], batch: int, handle_sizes: list[int]):
    """What a calibration times: the runs that would share the largest template backend,
    with their own terrains and initial bodies, at ``batch`` bodies per step."""
    from mjxevo.sim import shared_backends
    from mjxevo.sim.calibrate import Sample

    members, shared, world = max(shared_backends(["hybrid"] * len(configs), [sim_settings(c) for c in configs]), key=lambda m: len(m[0]))
    return Sample(shared, world, [(configs[i].terrain, initial_bodies(configs[i])) for i in members], batch, handle_sizes)


def stored_decision(folders: list[Path]):
    """The backend (and gpu_share) the first of these run folders with a completed generation
    was simulated with, or None."""
    from mjxevo.sim.calibrate import Decision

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
    from mjxevo.sim.calibrate import decide

    out = list(configs)
    requests: dict[tuple, list[int]] = {}
    for i, cfg in enumerate(configs):
        requests.setdefault((cfg.backend, cfg.gpu_share), []).append(i)
    for (request, share), members in requests.items():
        try:
            d = decide(request, lambda: calibration_sample([configs[i] for i in members], batch, handle_sizes), gpu_share=share,
                       stored=stored_decision([folders[i] for i in members]), cache_dir=cache_dir, workers=workers,
                       log=(lambda msg: None) if quiet else None)
        except ValueError as e:
            raise UsageError(str(e)) from None
        if d.reason and not quiet:
            shown = f"hybrid (gpu_share {d.gpu_share:g})" if d.backend == "hybrid" else d.backend
            print(f"--backend {request} -> {shown}: {d.reason}", file=sys.stderr)
        for i in members:
            out[i] = dataclasses.replace(configs[i], backend=d.backend, gpu_share=d.gpu_share)
    return out
