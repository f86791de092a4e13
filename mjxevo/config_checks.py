"""How a config value given by a user is checked: `ConfigValueError`, `Check`, `RULES` (the
range or allowed values of every field, by class name), `check_value` and `from_dict`.

`mjxevo.config` defines the config dataclasses and re-exports everything here, so callers keep
using ``mjxevo.config.from_dict`` and ``C.RULES``.  This module names the classes only by name
(``RULES`` keys, ``type(obj).__name__``) and the tuples of allowed choices by "module:attribute",
and so imports nothing of mjxevo: `mjxevo.config` can import it without a circle.  A class whose
rules need the class itself registers them where it is defined (``RULES["ModuleGeometry"]`` in
`mjxevo.config`, ``RULES["RunConfig"]`` in `mjxevo.run.config`).
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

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
        "contact_timeconst": Check(0, 10),  # s; 0: MuJoCo's default solref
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
        "learner": Check(allowed="mjxevo.config:LEARNERS"),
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
