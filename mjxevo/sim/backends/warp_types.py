"""The types MuJoCo Warp's host side (`warp_backend`) and its device program (`warp_program`)
share: a template's layout (`_Layout`), one batch of bodies on the host (`WarpBatch`), and what
a program reads of the simulator that builds it (`ProgramHost`).  Lower than both, so that
neither imports the other for its annotations; no Warp here.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from mjxevo.config import BodyConfig, ControlConfig, FitnessConfig, PhysicsConfig
from mjxevo.sim.templates.template import Template


@dataclass(frozen=True)
class _Layout:
    """What every model of one template shares: the MuJoCo reference and per-world shapes."""

    reference: mujoco.MjModel  # the first body's model: structure and shared fields
    fields: tuple[str, ...]
    shapes: dict  # field -> shape of one world's row (vector components included)
    row_fields: list  # how `TemplateHost.body_rows` reads each field
    shared: list = dataclasses.field(default_factory=list)  # [mjw.Model of the reference on the CPU], built for `verify` only


@dataclass(frozen=True, eq=False)
class WarpBatch:
    """One batch of bodies in one template, on the host, ready to be written into a program."""

    template: Template
    rows: dict  # field -> [batch_size, ...] float32, one row per world
    set_slot: np.ndarray  # [B, H] int32
    hinge_active: np.ndarray  # [B, H] float32
    neighbours: np.ndarray  # [B, H, H] int32
    n_bodies: int  # real bodies; the rest of the batch repeats body 0
    token: int  # identifies the batch in a program's cache of what is loaded
    growth: int = 0  # the template (`template_growths`) the rows were written for

    def __len__(self) -> int:
        return len(self.set_slot)

    def with_rows(self, **rows: np.ndarray) -> "WarpBatch":
        """The same bodies with some per-body fields replaced (e.g. actuators switched off)."""
        unknown = set(rows) - set(self.rows)
        if unknown:
            raise ValueError(f"not per-body fields: {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, rows={**self.rows, **rows}, token=next(_TOKENS))


_TOKENS = itertools.count()


class ProgramHost(Protocol):
    """What `warp_program.Program` reads of the simulator that builds it (`WarpSimulator`)."""

    device: object
    physics: PhysicsConfig
    control: ControlConfig
    fitness: FitnessConfig
    body_cfg: BodyConfig
    ticks_per_graph: int
    broadphase: str | None
    max_sets: int
    derive_on_device: bool
    capture: bool
    cut_pairs: bool
    determinism_flags: int  # MuJoCo Warp's opt.deterministic
