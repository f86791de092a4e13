"""The simulators, one room each, behind the interface of `mjxevo.sim.interface`:

- ``mujoco``: MuJoCo C, one native MjModel per body over a process pool (`cpu`: `MujocoBackend`);
- ``mjx``: MJX-JAX, the template's rollout vmapped and sharded (`mjx_backend`; `MjxBackend`);
- ``warp``: MuJoCo Warp, each control tick one captured CUDA graph (`warp_backend`, its device
  program `warp_program`, their shared types `warp_types`; `WarpBackend`);
- ``hybrid``: each handle split between MuJoCo Warp and MuJoCo C, both at once (`hybrid`).

MJX and MuJoCo Warp share `template_backend.TemplateBackend` (bodies written into the templates
of `mjxevo.sim.templates`); `MjxBackend` and `WarpBackend` are its two thin subclasses there,
which load JAX or Warp only when built.  `make_backend` builds one by name; which one a run
uses, and which runs share one, is decided in `mjxevo.run.backends`.
"""

from __future__ import annotations

from mjxevo.config import TerrainConfig
from mjxevo.sim.backends.cpu import MujocoBackend
from mjxevo.sim.backends.hybrid import HybridBackend
from mjxevo.sim.backends.template_backend import MjxBackend, WarpBackend
from mjxevo.sim.interface import SimSettings, resolve_backend, warp_installed


def make_backend(name: str, settings: SimSettings, batch_size: int, workers: int | None = None, devices: int | None = None,
                 world: TerrainConfig | None = None, gpu_share: float | None = None, handle_sizes: list[int] | None = None,
                 largest_step: int | None = None):
    """The backend ``name`` (resolved: not auto) for batches of ``batch_size``; ``hybrid``
    needs its ``gpu_share`` (and takes the sizes of one step's handles, `HybridBackend`).
    ``largest_step``: the most bodies one `submit` will hold (a stream's generation 0),
    which a template backend then runs as one rollout too."""
    resolved, _ = resolve_backend(name, batch_size)
    if resolved == "hybrid":
        if gpu_share is None:
            raise ValueError("--backend hybrid needs a gpu_share (mjxevo.sim.calibrate.decide measures one)")
        if gpu_share > 0 and not warp_installed():
            raise ValueError("--backend hybrid: its GPU share runs on MuJoCo Warp; pip install -e \".[warp]\"")
        return HybridBackend(settings, batch_size, gpu_share, workers=workers, devices=devices, world=world, handle_sizes=handle_sizes,
                             largest_step=largest_step)
    if resolved == "mjx":
        return MjxBackend(settings, batch_size, workers=workers, devices=devices, world=world, largest_step=largest_step)
    if resolved == "warp":
        return WarpBackend(settings, batch_size, workers=workers, world=world, largest_step=largest_step)
    return MujocoBackend(settings, batch_size, workers)
