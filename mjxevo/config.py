"""Every number of the study as a named, overridable configuration value.

Defaults follow ../shared/SPEC.md (paper first, then the authors' code).  The
dataclasses are frozen and hashable so that they can be passed as static
arguments to jitted functions and stored verbatim in a run's database.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

# The checks of user-given values live in config_checks; re-exported so that callers keep
# reading them here (`C.from_dict`, `C.RULES`, `from mjxevo.config import ConfigValueError`).
from mjxevo.config_checks import FRACTION, POSITIVE, RULES, Check, ConfigValueError, check_value, from_dict  # noqa: F401

# 2: PhysicsConfig.max_contacts / max_geom_pairs, TerrainConfig.hill_geometry.
# 3: self-collision on by default, the torque limit on the joint's total, no interpenetration
#    at rest, PhysicsConfig.impratio / noslip_iterations, the preset's values stored with a run.
CONFIG_VERSION = 3


@dataclass(frozen=True)
class ModuleGeometry:
    """Revolve2 v1 module geometry (SPEC 1). Lengths are full edge lengths in m."""

    core_size: float = 0.089
    core_mass: float = 0.250
    brick_size: float = 0.0603
    brick_mass: float = 0.030
    # Active hinge: a frame fixed to the parent, a moving link carrying two servo boxes.
    hinge_frame_size: tuple[float, float, float] = (0.018, 0.053, 0.0165891)
    hinge_frame_mass: float = 0.011
    hinge_frame_offset: float = 0.009  # frame centre past the slot
    hinge_joint_offset: float = 0.034525  # joint past the slot
    servo1_size: tuple[float, float, float] = (0.0583, 0.0512, 0.020)
    servo1_mass: float = 0.058
    servo1_offset: float = 0.018  # past the joint, in the moving link's frame
    servo2_size: tuple[float, float, float] = (0.002, 0.053, 0.053)
    servo2_mass: float = 0.020
    servo2_offset: float = 0.04815
    hinge_next_slot_offset: float = 0.04915  # next slot past the joint
    # Joint and actuation.
    joint_range: float = 1.047197551
    torque_limit: float = 0.948013269
    max_speed: float = 6.338968228  # recorded; MuJoCo has no velocity limit to map it to
    armature: float = 0.02
    kp: float = 5.0
    kv: float = 0.05
    # Touch sensor box in front of every hinge.
    touch_half_size: float = 0.035
    touch_offset: float = 0.08  # along the moving link's x axis, from the joint

    @property
    def core_face_distance(self) -> float:
        return self.core_size / 2

    @property
    def brick_face_distance(self) -> float:
        return self.brick_size / 2


# Lengths, masses, gains and limits of the modules: physical quantities, all positive.  Registered
# here because the rule reads the class's fields, and config_checks does not import this module.
RULES["ModuleGeometry"] = {f.name: POSITIVE for f in dataclasses.fields(ModuleGeometry)}


@dataclass(frozen=True)
class BodyConfig:
    geometry: ModuleGeometry = field(default_factory=ModuleGeometry)
    max_modules: int = 30  # SPEC 1: three times the largest initial body
    initial_modules_min: int = 5
    initial_modules_max: int = 10
    brick_probability: float = 0.5
    # SPEC 1: robot geoms collide with each other except within a rigid cluster and between
    # a cluster and its parent (MuJoCo's parent filter), as in the authors' run.
    self_collision: bool = True


@dataclass(frozen=True)
class TerrainConfig:
    name: str = "flat"  # flat | hills
    hill_height: float = 0.35
    hill_period: float = 2.0
    hill_base: float = 0.8
    first_ridge: float = 1.1
    hill_profile: str = "triangle"  # triangle | sine
    length: float = 40.0  # along x (walking direction), centred on the spawn
    width: float = 40.0  # along y
    grid_step: float = 0.1  # heightfield resolution along x (m)
    # How hills are built: "hfield" (a 2-row heightfield, any profile) or "boxes" (two
    # slanted boxes per ridge on the ground plane: exact for the triangle profile, and in
    # MJX robot-vs-box pairs are culled to the nearest few, unlike heightfield prisms:
    # ~10x faster, bench/RESULTS.md).  "auto": boxes where they are exact, else hfield.
    hill_geometry: str = "auto"

    def __post_init__(self) -> None:
        if self.name not in TERRAINS:
            raise ValueError(f"terrain name {self.name!r}: allowed {', '.join(TERRAINS)}")
        if self.hill_profile not in ("triangle", "sine"):
            raise ValueError(f"hill_profile {self.hill_profile!r}: allowed triangle, sine")
        if self.hill_geometry not in ("auto", "hfield", "boxes"):
            raise ValueError(f"hill_geometry {self.hill_geometry!r}: allowed auto, hfield, boxes")
        if self.hill_geometry == "boxes" and (why := self._why_not_boxes()):
            raise ValueError(why)

    def _why_not_boxes(self) -> str | None:
        """Why box-built ridges would not be exactly these hills (None: they would be)."""
        if self.hill_profile != "triangle":
            return "hill_geometry 'boxes' builds triangle ridges only: use hill_profile 'triangle' or hill_geometry 'hfield'"
        if self.hill_height > self.hill_base / 2:
            # Steeper than 45 degrees, a slope box's far end would poke out of the other slope.
            return f"hill_geometry 'boxes' needs slopes <= 45 degrees: hill_height {self.hill_height} > hill_base / 2"
        return None

    @property
    def ridge_boxes(self) -> bool:
        """Whether hills are built from boxes (see hill_geometry)."""
        if self.hill_geometry == "auto":
            return self._why_not_boxes() is None
        return self.hill_geometry == "boxes"


TERRAINS = ("flat", "hills")


@dataclass(frozen=True)
class PhysicsConfig:
    name: str
    timestep: float
    integrator: str  # Euler | RK4 | implicitfast
    solver: str = "Newton"
    iterations: int = 100
    ls_iterations: int = 50
    tolerance: float = 1e-8
    cone: str = "pyramidal"
    impratio: float = 1.0  # frictional-to-normal impedance ratio (MuJoCo default 1)
    noslip_iterations: int = 0  # MuJoCo's post-solve no-slip iterations (MJX's JAX impl ignores them)
    # Contact softness: every geom's solref time constant (s; damping ratio 1), so every
    # contact gets it.  0: MuJoCo's default (0.02 s).  MuJoCo lifts it to at least 2 time steps.
    contact_timeconst: float = 0.0
    # MJX only: keep the `max_contacts` deepest contact candidates per step (MJX's
    # `max_contact_points`).  MJX computes a fixed set of contact slots (4 per robot
    # box and terrain), and every slot becomes constraint rows whether it touches or not;
    # a walking robot of <= 30 modules has at most ~25 penetrating contacts at once
    # (bench/RESULTS.md), so the cap drops only empty slots.  0: no cap.  MuJoCo C
    # has dynamic contacts and ignores it.
    max_contacts: int = 32
    # MJX only: box-box candidate pairs kept after a bounding-sphere cull (MJX's
    # `max_geom_pairs`), per group: robot vs terrain boxes, robot vs robot (self-collision);
    # plane and heightfield pairs are never culled.  0: off.  Measured (bench/RESULTS.md): a
    # ridge contact ranked beyond 64 in 3.6 % (evolved gaits) / 11 % (random, 5-30 modules) of
    # ticks on a slope, beyond 128 in 0 % / 0.9 %; robot-robot contacts never beyond 18.
    max_geom_pairs: int = 128

    def substeps(self, control_dt: float) -> int:
        n = control_dt / self.timestep
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"timestep {self.timestep} does not divide the control period {control_dt}")
        return int(round(n))


PHYSICS_PRESETS: dict[str, PhysicsConfig] = {
    # SPEC 6: the authors' settings.
    "reference": PhysicsConfig("reference", timestep=0.001, integrator="RK4", iterations=100, ls_iterations=50),
    # Ours: 5 ms implicit-fast Euler, few solver iterations; chosen by bench/bench_fidelity.py.
    "fast": PhysicsConfig("fast", timestep=0.005, integrator="implicitfast", iterations=4, ls_iterations=8),
    # Candidates measured next to it; see bench/RESULTS.md.
    "coarse": PhysicsConfig("coarse", timestep=0.01, integrator="implicitfast", iterations=4, ls_iterations=8),
    "balanced": PhysicsConfig("balanced", timestep=0.002, integrator="implicitfast", iterations=10, ls_iterations=20),
    # 5 ms semi-implicit Euler, Newton run to convergence (it stops at tolerance 1e-8, in ~2-3
    # iterations at 5 ms).  Measured on what evolution selects (bench/bench_evolved_fidelity.py,
    # issue 14): the closest to `reference` of every preset tried; and the integrator on which
    # MuJoCo C and MuJoCo Warp agree (docs/design.md).
    "euler": PhysicsConfig("euler", timestep=0.005, integrator="Euler", iterations=50, ls_iterations=50),
}
DEFAULT_PHYSICS = "euler"  # issue 14: the closest to `reference` on evolved gaits (bench/RESULTS.md)

# MuJoCo Warp's determinism on a GPU (its `opt.deterministic`, a bitmask of DeterminismType):
# the names of the flags each setting sets.  On a GPU MuJoCo Warp orders contacts and
# constraint rows by whichever thread came first and sums some quantities with float atomics,
# so without flags the same rollout run twice differs in the last digits, and two runs of a
# study then part.  "on": contacts sorted and constraint rows canonical (CONTACTS|CONSTRAINT);
# "all": float atomics order-invariant too (ATOMICS, ~10x the cost on an H100); "off": none,
# the fastest.  MuJoCo C and MJX ignore it; on Warp's CPU device kernels run in one order
# anyway, but "on" sorts the contacts, so its digits differ from "off"'s there too.
GPU_DETERMINISM: dict[str, tuple[str, ...]] = {
    "off": (),
    "on": ("CONTACTS", "CONSTRAINT"),
    "all": ("CONTACTS", "CONSTRAINT", "ATOMICS"),
}
DEFAULT_GPU_DETERMINISM = "on"  # 1.2x the step of "off" on an H100, and runs that repeat (bench/RESULTS.md, 2026-12-25)


@dataclass(frozen=True)
class ControlConfig:
    n_controllers: int = 1  # C in {1, 4, 8}
    genes_per_set: int = 5
    frequency_scale: float = 4.0  # F
    control_dt: float = 0.05  # 20 Hz
    duration: float = 30.0
    neighbour_distance: int = 2  # grid Manhattan distance

    @property
    def control_steps(self) -> int:
        return int(round(self.duration / self.control_dt))


LEARNERS = ("bo", "evosearch")  # `mjxevo.lifetime` runs them; named here so that --help needs no JAX


@dataclass(frozen=True)
class LearnConfig:
    learner: str = "bo"  # one of LEARNERS
    budget: int = 30
    kappa: float = 3.0
    length_scale: float = 0.2
    lamarckian: bool = False
    n_random: int = 10_000
    n_perturb: int = 10_000

    @property
    def first_step_rows(self) -> int:
        """Vectors per body its learning's first step evaluates: all its Latin-hypercube rows (SPEC 4), or 1 without any."""
        return 1 if self.learner == "evosearch" else max(1, initial_design_rows(self.budget))

    @property
    def sequential_steps(self) -> int:
        """Sequential steps of a body's learning: its evaluations, its Latin-hypercube rows
        counted as one step (B=30: 28, B=50: 46; B=1 and evosearch: 1)."""
        evaluations = 1 if self.learner == "evosearch" else self.budget
        return evaluations - (self.first_step_rows - 1)


def initial_design_rows(budget: int) -> int:
    """SPEC 4: a BO run of ``budget`` evaluations starts with max(1, B // 10) Latin-hypercube rows (none for B = 1)."""
    return 0 if budget == 1 else max(1, budget // 10)


@dataclass(frozen=True)
class EvolveConfig:
    population: int = 50
    offspring: int = 10
    parent_tournament: int = 4
    survivor_tournament: int = 4
    p_add: float = 0.2
    p_remove: float = 0.2
    p_switch: float = 0.2
    switch_redraw_probability: float = 0.8
    generations: int | None = None  # None: the paper's 9995 for B = 1, else 495


@dataclass(frozen=True)
class FitnessConfig:
    fall_z: float = -1.0  # core below this -> fitness 0
    spawn_clearance: float = 0.1


def physics_preset(name: str) -> PhysicsConfig:
    if name not in PHYSICS_PRESETS:
        raise ValueError(f"--physics {name!r}: allowed {', '.join(PHYSICS_PRESETS)}")
    return PHYSICS_PRESETS[name]


def to_dict(cfg: Any) -> Any:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), sort_keys=True)
