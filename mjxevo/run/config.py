"""A run's configuration: `RunConfig`, and how one invocation's flags and --config file
become validated RunConfigs.

Owns the vocabulary of a --config file (its tables, and the top-level keys named like the
flags), the layering of the command line over the file (a flag overrides the file, a note
says so), the check of every value (type, range, allowed values) before anything is
written, and `UsageError`: bad input, reported as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from mjxevo import config as C

EXIT_USAGE = 2


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    backend: str = "auto"
    # --backend hybrid: the share of each handle's bodies simulated on the GPU (the rest on
    # MuJoCo C); None: measured by the calibration at the start, then stored with the run.
    gpu_share: float | None = None
    # MuJoCo Warp on a GPU: "on" makes two runs of the same config equal bit for bit, "off" is
    # faster and they part in the last digits (mjxevo.config.GPU_DETERMINISM).  Stored with the run.
    gpu_determinism: str = C.DEFAULT_GPU_DETERMINISM
    physics: str = C.DEFAULT_PHYSICS
    generations: int = 495
    body: C.BodyConfig = field(default_factory=C.BodyConfig)
    terrain: C.TerrainConfig = field(default_factory=C.TerrainConfig)
    control: C.ControlConfig = field(default_factory=C.ControlConfig)
    learn: C.LearnConfig = field(default_factory=C.LearnConfig)
    evolve: C.EvolveConfig = field(default_factory=C.EvolveConfig)
    fitness: C.FitnessConfig = field(default_factory=C.FitnessConfig)
    # At the end of the run, re-simulate its final top 10 under `reference` and under its own
    # physics with the spawn moved 1e-6 m (mjxevo.audit): "on" | "off".  Decides nothing of
    # the run's results, so a resumed run may change it.
    audit: str = "on"

    @property
    def name(self) -> str:
        return f"c{self.control.n_controllers}-s{self.seed}"

    def deterministic_dict(self) -> dict:
        """What decides the results (the backend is resolved before this is stored), plus
        the `DERIVED_CONFIG_KEYS`: written for readers and compared on resume, never read back."""
        d = dataclasses.asdict(self)
        d["config_version"] = C.CONFIG_VERSION
        d["physics_settings"] = dataclasses.asdict(C.physics_preset(self.physics))  # the preset's values, not only its name
        return d


DERIVED_CONFIG_KEYS = ("config_version", "physics_settings")


def default_generations(budget: int) -> int:
    return 9995 if budget == 1 else 495


def parse_int_list(text: str, label: str) -> list[int]:
    """'0-4' or '0,2,5' or '3' -> list of ints; ``label`` names the input in errors."""
    out: list[int] = []
    for part in text.split(","):
        try:
            if "-" in part.strip()[1:]:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise UsageError(f"{label}: the range {lo}-{hi} is reversed; write {hi}-{lo}")
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise UsageError(f"{label}: expected integers like 0-4 or 0,2,5") from None
    if not out or len(set(out)) != len(out):
        raise UsageError(f"{label}: expected distinct integers like 0-4 or 0,2,5")
    return out


SECTION_TYPES = {
    "body": C.BodyConfig,
    "terrain": C.TerrainConfig,
    "control": C.ControlConfig,
    "learn": C.LearnConfig,
    "evolve": C.EvolveConfig,
    "fitness": C.FitnessConfig,
}
# Top-level keys of a --config file, each also a command-line flag (hill_height: --hill-height),
# and where its value lives in a RunConfig.  A table key at the same place ([evolve] population)
# sets the same value: a file may give both only when they agree.
SHORTHANDS: dict[str, tuple[str, ...]] = {
    "env": ("terrain", "name"),
    "budget": ("learn", "budget"),
    "learner": ("learn", "learner"),
    "lamarckian": ("learn", "lamarckian"),
    "population": ("evolve", "population"),
    "offspring": ("evolve", "offspring"),
    "generations": ("evolve", "generations"),
    "hill_height": ("terrain", "hill_height"),
    "max_modules": ("body", "max_modules"),
    "duration": ("control", "duration"),
    "seed": ("seed",),
    "backend": ("backend",),
    "gpu_share": ("gpu_share",),
    "gpu_determinism": ("gpu_determinism",),
    "physics": ("physics",),
    "audit": ("audit",),
}
RUN_LISTS = {"controllers": ("control", "n_controllers"), "seeds": ("seed",)}  # several runs
HOST_KEYS = ("workers", "devices")  # how to compute, not what: not stored, free to change on --resume
TOP_LEVEL_FILE_KEYS = set(SHORTHANDS) | set(RUN_LISTS) | set(HOST_KEYS)

C.RULES["RunConfig"] = {
    "seed": C.Check(lo=0),
    "backend": C.Check(allowed="mjxevo.sim:BACKENDS"),
    "gpu_share": C.Check(0, 1),
    "gpu_determinism": C.Check(allowed="mjxevo.config:GPU_DETERMINISM"),
    "physics": C.Check(allowed="mjxevo.config:PHYSICS_PRESETS"),
    "generations": C.Check(lo=0),
    "audit": C.Check(allowed="mjxevo.audit:MODES"),
}


def read_toml(path, label: str, missing: str, expected: str) -> dict:
    """A TOML file's contents (``path``: anything with read_text()); a one-line UsageError
    that starts with ``label`` when it is absent ("no such <missing>"), a folder ("expected
    <expected>") or not TOML."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{label}: no such {missing}") from None
    except IsADirectoryError:
        raise UsageError(f"{label}: is a folder, expected {expected}") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{label}: not valid TOML ({e})") from None


def load_config_file(path: Path) -> dict:
    data = read_toml(path, f"--config {path}", "file", "a TOML file")
    for key in data:
        if key not in SECTION_TYPES and key not in TOP_LEVEL_FILE_KEYS:
            raise UsageError(f"--config {path}: unknown key {key!r}; allowed: {', '.join(sorted(TOP_LEVEL_FILE_KEYS | set(SECTION_TYPES)))}")
    return data


@dataclass(frozen=True)
class Given:
    """A value the user gave, and how it is named in messages ("--population 10",
    "c.toml: [evolve] population = 10")."""

    value: object
    label: str
    from_flag: bool = False


@dataclass
class Request:
    """Everything one invocation asks for, validated value by value, before anything is run."""

    values: dict  # RunConfig path (tuple of field names) -> Given
    controllers: Given | None  # list of controller counts
    seeds: Given | None  # list of seeds
    host: dict  # workers, devices (int or None)

    def label(self, path: tuple, fallback: str | None = None) -> str:
        for p, g in self.values.items():
            if p[: len(path)] == path:
                return g.label
        return fallback or ".".join(path)


def _flag(key: str) -> str:
    return "--" + key.replace("_", "-")


def _check_leaf(path: tuple, given: Given) -> Given:
    """Type and range of one value at ``path`` of a RunConfig; a UsageError names it."""
    cls = RunConfig
    for key in path[:-1]:
        hint = typing.get_type_hints(cls).get(key)
        if hint is None or not dataclasses.is_dataclass(hint):
            break
        cls = hint
    else:
        try:
            return dataclasses.replace(given, value=C.check_value(cls, path[-1], given.value))
        except C.ConfigValueError as e:
            raise UsageError(f"{given.label}: {e.reason}") from None
    raise UsageError(f"{given.label}: {'.'.join(path[:-1])} is not a table")


def _leaves(table: dict, path: tuple) -> list[tuple[tuple, object]]:
    out = []
    for k, v in table.items():
        out.extend(_leaves(v, (*path, k)) if isinstance(v, dict) else [((*path, k), v)])
    return out


def _int_list(g: Given) -> list[int]:
    """A list of ints from a flag's text ('0-4', '0,3,7', '3') or a file's list, text or int."""
    value = g.value
    if isinstance(value, list):
        if not value or not all(isinstance(v, int) and not isinstance(v, bool) for v in value) or len(set(value)) != len(value):
            raise UsageError(f"{g.label}: expected a list of distinct integers like [0, 1, 2]")
        return list(value)
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise UsageError(f"{g.label}: expected integers like 0-4 or 0,2,5")
    return parse_int_list(str(value).replace(" ", ""), g.label)


def _run_list(listed: Given, path: tuple) -> Given:
    """The checked list of values at ``path`` (controller counts or seeds), one per run."""
    items = _int_list(listed)
    for v in items:
        _check_leaf(path, Given(v, f"{listed.label.split(' ')[0]} {v}" if listed.from_flag else f"{listed.label} ({v})"))
    return dataclasses.replace(listed, value=items)


def _checked_layer(values: dict, lists: dict, host: dict) -> None:
    """Check, in place, every value of one source (the file, or the flags) on its own, so
    that a wrong value is refused even where the other source overrides it."""
    for path in values:
        values[path] = _check_leaf(path, values[path])
    for key in lists:
        lists[key] = _run_list(lists[key], RUN_LISTS[key])
    for g in host.values():
        if isinstance(g.value, bool) or not isinstance(g.value, int) or g.value < 1:
            raise UsageError(f"{g.label}: must be an integer >= 1")


def _file_layer(file: dict, src: str) -> tuple[dict, dict, dict]:
    values: dict[tuple, Given] = {}
    for section in SECTION_TYPES:
        table = file.get(section)
        if table is None:
            continue
        if not isinstance(table, dict):
            raise UsageError(f"{src}: {section} = {table!r}: must be a table [{section}]")
        for path, v in _leaves(table, (section,)):
            values[path] = Given(v, f"{src}: [{'.'.join(path[:-1])}] {path[-1]} = {v!r}")

    def both(g: Given, other: Given) -> UsageError:
        return UsageError(f"{g.label} and {other.label.split(': ', 1)[1]} disagree; give one of them")

    for key, path in SHORTHANDS.items():
        if key in file:
            g = Given(file[key], f"{src}: {key} = {file[key]!r}")
            if path in values and values[path].value != g.value:
                raise both(g, values[path])
            values[path] = g
    if "seed" in file and "seeds" in file:
        raise UsageError(f"{src}: seed and seeds: give one of them")
    lists = {k: Given(file[k], f"{src}: {k} = {file[k]!r}") for k in RUN_LISTS if k in file}
    host = {k: Given(file[k], f"{src}: {k} = {file[k]!r}") for k in HOST_KEYS if k in file}
    _checked_layer(values, lists, host)
    n_path = RUN_LISTS["controllers"]
    if "controllers" in lists and n_path in values and lists["controllers"].value != [values[n_path].value]:
        raise both(lists["controllers"], values[n_path])
    return values, lists, host


def _flag_layer(a: argparse.Namespace) -> tuple[dict, dict, dict]:
    if a.seeds is not None and a.seed is not None:
        raise UsageError("--seed and --seeds: give one of them")
    values, lists, host = {}, {}, {}
    for key in [*SHORTHANDS, *RUN_LISTS, *HOST_KEYS]:
        v = getattr(a, key, None)
        if v is None:
            continue
        g = Given(v, _flag(key) if v is True else f"{_flag(key)} {v!r}" if isinstance(v, str) else f"{_flag(key)} {v}", from_flag=True)
        if key in RUN_LISTS:
            lists[key] = g
        elif key in HOST_KEYS:
            host[key] = g
        else:
            values[SHORTHANDS[key]] = g
    _checked_layer(values, lists, host)
    return values, lists, host


def read_request(a: argparse.Namespace) -> Request:
    """The values the command line and its --config file give, each checked.

    Precedence: a flag on the command line over the file (a note says so).  Inside the file
    a top-level key and the table key for the same value must agree."""
    values, lists, host = _file_layer(load_config_file(a.config), str(a.config)) if a.config else ({}, {}, {})
    flag_values, flag_lists, flag_host = _flag_layer(a)
    overridden = []
    # A flag replaces the file's value for the same thing, however the file named it.
    same = {("seed",): ["seeds"], RUN_LISTS["controllers"]: []}
    for path, g in flag_values.items():
        overridden += [values.pop(path)] if path in values else []
        overridden += [lists.pop(k) for k in same.get(path, []) if k in lists]
        values[path] = g
    for key, g in flag_lists.items():
        path = RUN_LISTS[key]
        overridden += [lists.pop(key)] if key in lists else []
        overridden += [values.pop(path)] if path in values else []
        lists[key] = g
    for key, g in flag_host.items():
        overridden += [host.pop(key)] if key in host else []
        host[key] = g
    if overridden and not getattr(a, "quiet", False):
        print(f"note: the command line overrides {', '.join(g.label for g in overridden)}", file=sys.stderr)
    controllers = lists.get("controllers")
    if controllers is None and RUN_LISTS["controllers"] in values:
        g = values.pop(RUN_LISTS["controllers"])
        controllers = dataclasses.replace(g, value=[g.value])
    elif controllers is not None:
        values.pop(RUN_LISTS["controllers"], None)
    seeds = lists.get("seeds")
    if seeds is None and ("seed",) in values:
        g = values.pop(("seed",))
        seeds = dataclasses.replace(g, value=[g.value])
    return Request(values, controllers, seeds, {k: host[k].value if k in host else None for k in HOST_KEYS})


def with_values(base: dict, req: Request) -> dict:
    """``base`` (a RunConfig dict) with every requested value set."""
    out = json.loads(json.dumps(base))
    for path, g in req.values.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = list(g.value) if isinstance(g.value, tuple) else g.value
    return out


def build_config(values: dict, req: Request, controllers: int, seed: int) -> RunConfig:
    """One RunConfig from a full dict; a refused combination names the user's keys."""
    d = dict(values, seed=seed)
    d["control"] = dict(d["control"], n_controllers=controllers)
    d["generations"] = d["evolve"]["generations"]
    try:
        cfg = C.from_dict(RunConfig, d)
        C.physics_preset(cfg.physics).substeps(cfg.control.control_dt)
        if cfg.gpu_share is not None and cfg.backend != "hybrid":
            raise UsageError(f"{req.label(('gpu_share',))}: only with backend hybrid (the backend is {cfg.backend!r})")
    except C.ConfigValueError as e:
        paths = [tuple(f.split(".")) for f in e.fields] or [()]
        label = next((req.label(p) for p in paths if any(q[: len(p)] == p for q in req.values)), e.fields[0] if e.fields else "config")
        raise UsageError(f"{label}: {e.reason}") from None
    except ValueError as e:  # the physics timestep does not divide the control period
        raise UsageError(f"{req.label(('physics',), 'physics ' + repr(d['physics']))}: {e}") from None
    return cfg


def configs_from_args(a: argparse.Namespace) -> tuple[list[RunConfig], dict]:
    """All new runs this invocation asks for, validated; plus host-only options."""
    req = read_request(a)
    values = with_values(dataclasses.asdict(RunConfig()), req)
    if values["evolve"]["generations"] is None:
        values["evolve"]["generations"] = default_generations(values["learn"]["budget"])
    controllers = req.controllers.value if req.controllers else [1]
    seeds = req.seeds.value if req.seeds else [0]
    runs = [build_config(values, req, c, s) for c in controllers for s in seeds]
    return runs, req.host
