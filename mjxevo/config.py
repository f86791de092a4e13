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


@dataclass(frozen=True)
class LearnConfig:
    learner: str = "bo"  # bo | random | evosearch
    budget: int = 30
    kappa: float = 3.0
    length_scale: float = 0.2
    lamarckian: bool = False
    n_random: int = 10_000
    n_perturb: int = 10_000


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


# ---- validation of user-given values ------------------------------------------------------------
#
# Every field of every config dataclass is checked when it is built from a dict (a --config file,
# a study file, a stored run): its type from the field's annotation, and its range or allowed
# values from RULES below, so that a wrong value is refused before anything is written instead of
# failing deep inside a generation.  Checks that involve several fields are in `_consistency`.


class ConfigValueError(ValueError):
    """A refused config value: ``fields`` are dotted paths (relative to the dict given to
    `from_dict`) of the values involved, ``reason`` says what is allowed."""

    def __init__(self, fields: tuple[str, ...], reason: str):
        self.fields, self.reason = tuple(fields), reason
        super().__init__(f"{', '.join(self.fields)}: {reason}" if self.fields else reason)


@dataclass(frozen=True)
class Check:
    """Range (``lo``/``hi``, inclusive unless ``*_open``) or allowed values of one field.

    ``allowed`` is a tuple, or "module:attribute" naming a tuple defined where the choice is
    implemented (read when checked, so that a new backend or learner needs no edit here)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    allowed: tuple | str | None = None
    even: bool = False

    def choices(self) -> tuple:
        if isinstance(self.allowed, str):
            import importlib

            module, attr = self.allowed.split(":")
            return tuple(getattr(importlib.import_module(module), attr))
        return tuple(self.allowed)

    def problem(self, value, integer: bool = False) -> str | None:
        """Why ``value`` (already of the right type; ``integer``: of an int field) is refused, or None."""
        if self.allowed is not None:
            choices = self.choices()
            return None if value in choices else f"allowed {', '.join(map(str, choices))}"
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if (self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo))) or (
                    self.hi is not None and (v > self.hi or (self.hi_open and v == self.hi))):
                return self.describe(integer)
            if self.even and v % 2:
                return self.describe(integer)
        return None

    def describe(self, integer: bool = False) -> str:
        even = "an even number " if self.even else ""
        if self.lo is not None and self.hi is not None:
            if integer and not (self.lo_open or self.hi_open):
                return f"allowed {even}{_num(self.lo)}..{_num(self.hi)}"
            return f"allowed {even}{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"must be {even}{'>' if self.lo_open else '>='} {_num(self.lo)}"
        return f"must be {even}{'<' if self.hi_open else '<='} {_num(self.hi)}"


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else str(v)


POSITIVE = Check(lo=0, lo_open=True)
FRACTION = Check(lo=0, hi=1)
RULES: dict[str, dict[str, Check]] = {
    # Lengths, masses, gains and limits of the modules: physical quantities, all positive.
    "ModuleGeometry": {f.name: POSITIVE for f in dataclasses.fields(ModuleGeometry)},
    "BodyConfig": {
        "max_modules": Check(1, 200),
        "initial_modules_min": Check(1, 200),
        "initial_modules_max": Check(1, 200),
        "brick_probability": FRACTION,
    },
    "TerrainConfig": {
        "name": Check(allowed="mjxevo.config:TERRAINS"),
        "hill_height": Check(0, 2),
        "hill_period": Check(0, 100, lo_open=True),
        "hill_base": Check(0, 100, lo_open=True),
        "first_ridge": Check(0, 100),
        "hill_profile": Check(allowed=("triangle", "sine")),
        "length": Check(0, 10_000, lo_open=True),
        "width": Check(0, 10_000, lo_open=True),
        "grid_step": Check(0, 10, lo_open=True),
        "hill_geometry": Check(allowed=("auto", "hfield", "boxes")),
    },
    "PhysicsConfig": {
        "name": Check(allowed="mjxevo.config:PHYSICS_PRESETS"),
        "timestep": Check(0, 1, lo_open=True),
        "integrator": Check(allowed=("Euler", "RK4", "implicit", "implicitfast")),
        "solver": Check(allowed=("Newton", "CG", "PGS")),
        "iterations": Check(1, 10_000),
        "ls_iterations": Check(0, 10_000),
        "tolerance": Check(0, 1),
        "cone": Check(allowed=("pyramidal", "elliptic")),
        "impratio": Check(0, 1000, lo_open=True),  # MuJoCo: ratio of frictional to normal impedance, > 0
        "noslip_iterations": Check(0, 10_000),
        "max_contacts": Check(0, 100_000),
        "max_geom_pairs": Check(0, 100_000),
    },
    "ControlConfig": {
        "n_controllers": Check(1, 8),
        "genes_per_set": Check(allowed=(5,)),  # the oscillator of SPEC 3 has 5 genes
        "frequency_scale": Check(0, 1000, lo_open=True),
        "control_dt": Check(0, 10, lo_open=True),
        "duration": Check(0, 600, lo_open=True),
        "neighbour_distance": Check(0, 100),
    },
    "LearnConfig": {
        "learner": Check(allowed="mjxevo.lifetime:LEARNERS"),
        "budget": Check(lo=1),
        "kappa": Check(0, 1000),
        "length_scale": Check(0, 1000, lo_open=True),
        "n_random": Check(1, 10_000_000),
        "n_perturb": Check(0, 10_000_000),
    },
    "EvolveConfig": {
        "population": Check(lo=2),
        "offspring": Check(lo=2, even=True),
        "parent_tournament": Check(1, 10_000),
        "survivor_tournament": Check(1, 10_000),
        "p_add": FRACTION,
        "p_remove": FRACTION,
        "p_switch": FRACTION,
        "switch_redraw_probability": FRACTION,
        "generations": Check(lo=0),
    },
    "FitnessConfig": {
        "fall_z": Check(-100, 100),
        "spawn_clearance": Check(0, 10),
    },
}


def _consistency(obj: Any) -> ConfigValueError | None:
    """Checks that involve several fields of one config."""
    name = type(obj).__name__
    if name == "BodyConfig":
        if obj.initial_modules_min > obj.initial_modules_max:
            return ConfigValueError(("initial_modules_min", "initial_modules_max"),
                                    f"initial_modules_min {obj.initial_modules_min} > initial_modules_max {obj.initial_modules_max}")
        if obj.initial_modules_max > obj.max_modules:
            return ConfigValueError(("max_modules", "initial_modules_max"),
                                    f"max_modules {obj.max_modules} is below initial_modules_max {obj.initial_modules_max}: allowed {obj.initial_modules_max}..200")
    if name == "EvolveConfig" and obj.p_add + obj.p_remove + obj.p_switch > 1 + 1e-12:
        return ConfigValueError(("p_add", "p_remove", "p_switch"),
                                f"p_add + p_remove + p_switch = {obj.p_add + obj.p_remove + obj.p_switch:g}: must be <= 1")
    if name == "ControlConfig" and obj.duration < obj.control_dt:
        return ConfigValueError(("duration", "control_dt"), f"duration {obj.duration} s is shorter than one control period ({obj.control_dt} s)")
    if name == "TerrainConfig" and obj.grid_step >= obj.length:
        return ConfigValueError(("grid_step", "length"), f"grid_step {obj.grid_step} must be below the terrain length {obj.length}")
    return None


def _kind(annotation) -> tuple[str, Any]:
    """('dataclass', cls) | ('optional', inner) | ('tuple', n) | ('int'|'float'|'bool'|'str', None)."""
    import types
    import typing

    if dataclasses.is_dataclass(annotation):
        return "dataclass", annotation
    args = typing.get_args(annotation)
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        inner = [a for a in args if a is not type(None)]
        return "optional", inner[0]
    if typing.get_origin(annotation) is tuple:
        return "tuple", len(args)
    return annotation.__name__, None


_EXPECTED = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string"}


def check_value(cls: type, name: str, value: Any) -> Any:
    """``value`` for field ``name`` of ``cls``, type-checked (ints are accepted for floats) and
    range-checked; raises ConfigValueError((name,), reason).  Nested dataclasses: a dict."""
    import math
    import typing

    hints = typing.get_type_hints(cls)
    if name not in hints:
        raise ConfigValueError((), f"unknown config key {name!r} for {cls.__name__}: allowed {', '.join(f.name for f in dataclasses.fields(cls))}")
    kind, arg = _kind(hints[name])
    if kind == "optional":
        if value is None:
            return None
        kind, arg = _kind(arg)
    if kind == "dataclass":
        if isinstance(value, arg):
            return value
        if not isinstance(value, dict):
            raise ConfigValueError((name,), f"must be a table of {arg.__name__} keys, got {value!r}")
        try:
            return from_dict(arg, value)
        except ConfigValueError as e:
            raise ConfigValueError(tuple(f"{name}.{f}" for f in e.fields) or (name,), e.reason) from None

    def number(v, integer: bool):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise ConfigValueError((name,), f"must be {'an integer' if integer else 'a number'}, got {v!r}")
        if not integer and not math.isfinite(v):
            raise ConfigValueError((name,), f"must be a finite number, got {v!r}")
        return int(v) if integer else float(v)

    if kind == "tuple":
        if not isinstance(value, (list, tuple)) or len(value) != arg:
            raise ConfigValueError((name,), f"must be a list of {arg} numbers, got {value!r}")
        value = tuple(number(v, False) for v in value)
    elif kind in ("int", "float"):
        value = number(value, kind == "int")
    elif kind == "bool":
        if not isinstance(value, bool):
            raise ConfigValueError((name,), f"must be true or false, got {value!r}")
    elif kind == "str":
        if not isinstance(value, str):
            raise ConfigValueError((name,), f"must be a string, got {value!r}")
    rule = RULES.get(cls.__name__, {}).get(name)
    why = rule.problem(value, kind == "int") if rule is not None else None
    if why:
        raise ConfigValueError((name,), why)
    return value


def from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (nested) config dataclass from a dict: unknown keys, wrong types, values out
    of range and inconsistent combinations raise ConfigValueError (a ValueError)."""
    if not isinstance(data, dict):
        raise ConfigValueError((), f"expected a table of {cls.__name__} keys, got {data!r}")
    kwargs = {key: check_value(cls, key, value) for key, value in data.items()}
    try:
        obj = cls(**kwargs)
    except ConfigValueError:
        raise
    except (TypeError, ValueError) as e:  # a __post_init__ check
        raise ConfigValueError((), str(e)) from None
    problem = _consistency(obj)
    if problem is not None:
        raise problem
    return obj
