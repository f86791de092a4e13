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

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
import tomllib
import typing
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body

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


# ---- argument parsing ---------------------------------------------------------------------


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


def build_parser() -> argparse.ArgumentParser:
    from mjxevo.lifetime import LEARNERS
    from mjxevo.sim import BACKENDS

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
    p.add_argument("--learner", help=f"lifetime learner: {', '.join(LEARNERS)} (default bo)")
    p.add_argument("--lamarckian", action="store_true", default=None, help="write learned controllers back into the genotype")
    p.add_argument("--backend", help=f"simulator: {', '.join(BACKENDS)} (default auto: the one this machine measures fastest for the batch at the start; mujoco without a GPU)")
    p.add_argument("--gpu-share", type=float, help="with --backend hybrid: the share of each step's bodies on MuJoCo Warp, the rest on MuJoCo C (default: calibrated at the start and stored)")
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
--resume never starts a run.
"""


def _presets_help() -> str:
    return ", ".join(f"{name} ({p.timestep * 1000:g} ms {p.integrator}, {p.iterations} solver iterations)" for name, p in C.PHYSICS_PRESETS.items())


_SECTION_TYPES = {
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
    "physics": ("physics",),
    "audit": ("audit",),
}
RUN_LISTS = {"controllers": ("control", "n_controllers"), "seeds": ("seed",)}  # several runs
HOST_KEYS = ("workers", "devices")  # how to compute, not what: not stored, free to change on --resume
_TOP_LEVEL_FILE_KEYS = set(SHORTHANDS) | set(RUN_LISTS) | set(HOST_KEYS)

C.RULES["RunConfig"] = {
    "seed": C.Check(lo=0),
    "backend": C.Check(allowed="mjxevo.sim:BACKENDS"),
    "gpu_share": C.Check(0, 1),
    "physics": C.Check(allowed="mjxevo.config:PHYSICS_PRESETS"),
    "generations": C.Check(lo=0),
    "audit": C.Check(allowed="mjxevo.audit:MODES"),
}


def load_config_file(path: Path) -> dict:
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"--config {path}: no such file") from None
    except IsADirectoryError:
        raise UsageError(f"--config {path}: is a folder, expected a TOML file") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"--config {path}: not valid TOML ({e})") from None
    for key in data:
        if key not in _SECTION_TYPES and key not in _TOP_LEVEL_FILE_KEYS:
            raise UsageError(f"--config {path}: unknown key {key!r}; allowed: {', '.join(sorted(_TOP_LEVEL_FILE_KEYS | set(_SECTION_TYPES)))}")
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
    for section in _SECTION_TYPES:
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


def _with_values(base: dict, req: Request) -> dict:
    """``base`` (a RunConfig dict) with every requested value set."""
    out = json.loads(json.dumps(base))
    for path, g in req.values.items():
        d = out
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = list(g.value) if isinstance(g.value, tuple) else g.value
    return out


def _build(values: dict, req: Request, controllers: int, seed: int) -> RunConfig:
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
    values = _with_values(dataclasses.asdict(RunConfig()), req)
    if values["evolve"]["generations"] is None:
        values["evolve"]["generations"] = default_generations(values["learn"]["budget"])
    controllers = req.controllers.value if req.controllers else [1]
    seeds = req.seeds.value if req.seeds else [0]
    runs = [_build(values, req, c, s) for c in controllers for s in seeds]
    return runs, req.host


# ---- one run's state and persistence ----------------------------------------------------------


@dataclass
class Member:
    id: int
    body: Body
    fitness: float
    params: tuple = ()  # its learned controller (what the end-of-run audit simulates again)


class RunState:
    """One run: its database, its population, and where it is."""

    def __init__(self, cfg: RunConfig, folder: Path, resume: bool, resolved_backend: str, quiet: bool = True):
        from mjxevo.store import RunDatabase

        self.cfg = cfg
        self.folder = folder
        self.db_path = folder / "run.sqlite"
        self.checkpoint_dir = folder / "checkpoint"
        stored = dict(cfg.deterministic_dict(), backend=resolved_backend)
        exists = self.db_path.exists()
        if exists and stored_run(folder).generations == 0:
            # Nothing of it was completed (e.g. a config that failed in its first generation):
            # starting it again loses nothing, and must not need the folder deleted by hand.
            if not quiet:
                print(f"note: {folder} holds a run that completed no generation; starting it again", file=sys.stderr)
            _remove_run_files(folder)
            exists = False
        if exists and not resume:
            raise UsageError(f"--out: {folder} already holds a run; pass --resume to continue it, or choose another --out")
        make_folder(folder, "--out")
        try:
            self.db = RunDatabase(self.db_path)
        except ValueError as e:
            raise UsageError(f"--resume: {self.db_path}: {e}") from None
        except Exception as e:  # sqlite3.DatabaseError: not a database, corrupt
            raise UsageError(f"--resume: {self.db_path} is not a readable run database ({e})") from None
        self.population: list[Member] = []
        self.next_generation = 0
        self.next_id = 0
        self.evaluations = 0
        self.bodies = 0
        self.checkpoint: dict | None = None
        previous = self.db.get_meta("config") if exists else None
        if previous is None:
            # The physics a run was simulated with, readable without parsing the config.
            self.db.write_meta(config=stored, seed=cfg.seed, physics=stored["physics_settings"], self_collision=cfg.body.self_collision)
            return
        old = json.loads(previous) if isinstance(previous, str) else previous
        if old.get("config_version") != C.CONFIG_VERSION:
            raise UsageError(f"--resume: {folder} was written by config version {old.get('config_version')}, this mjxevo reads version {C.CONFIG_VERSION}")
        diff = config_differences(old, stored)
        if diff:
            raise UsageError(f"--resume: {folder} was run with a different config ({'; '.join(diff)}); use the same flags or another --out")
        self._restore()

    def _restore(self) -> None:
        last_db = self.db.last_complete_generation()
        if last_db is None:
            return
        ckpt = latest_checkpoint(self.checkpoint_dir)
        if ckpt is None and last_db == 0:
            # Killed between generation 0's transaction and its checkpoint (the order a commit
            # writes them in): nothing to resume from, and generation 0 recomputes the same rows.
            self.db.truncate_after(None)
            return
        if ckpt is None:
            raise UsageError(f"--resume: {self.checkpoint_dir} holds no readable checkpoint for a run with {last_db + 1} generations in its database")
        gen, state = ckpt
        last = min(gen, last_db)
        if gen > last_db:
            raise UsageError(f"--resume: checkpoint generation {gen} is newer than the database ({last_db}); the run folder is inconsistent")
        self.db.truncate_after(last)
        self.checkpoint = state
        rows = self.db.load_population(last)
        self.population = [Member(int(r["id"]), Body.from_json(r["genotype"]), float(r["fitness"]), tuple(r["learned_params"] or ()))
                           for r in rows]
        stats = {s["generation"]: s for s in self.db.generation_stats()}[last]
        self.evaluations, self.bodies = int(stats["evaluations"]), int(stats["bodies"])
        self.next_id = self.db.max_individual_id() + 1
        self.next_generation = last + 1

    @property
    def done(self) -> bool:
        return self.next_generation > self.cfg.generations


RESUMABLE_CHANGES = {"generations", "audit"}  # a resumed run may be extended, and audited or not


def config_differences(stored, asked, path: str = "") -> list[str]:
    """Every difference between two stored-config dicts ('path: stored X, asked Y'), except
    the ones a resumed run may change."""
    if isinstance(stored, dict) and isinstance(asked, dict):
        out = []
        for k in sorted(set(stored) | set(asked)):
            if k not in RESUMABLE_CHANGES:
                out += config_differences(stored.get(k), asked.get(k), f"{path}.{k}" if path else k)
        return out
    if isinstance(stored, (list, tuple)) and isinstance(asked, (list, tuple)):
        stored, asked = list(stored), list(asked)
    return [] if stored == asked else [f"{path}: stored {stored!r}, asked {asked!r}"]


def check_folder(folder: Path, flag: str) -> None:
    """A one-line UsageError when a file stands where ``folder`` or one of its parents would be."""
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise UsageError(f"{flag} {folder}: {'it' if p == folder else p} is a file, not a folder")


def check_output_file(path: Path, flag: str) -> None:
    """A one-line UsageError when an output file's name is a folder, or a file stands where
    one of its folders would be."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder; give a file name")
    check_folder(path.parent, flag)


def make_folder(folder: Path, flag: str) -> None:
    """mkdir -p, with a one-line UsageError when a file (or no permission) is in the way."""
    check_folder(folder, flag)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {folder}: cannot create the folder ({e.strerror or e})") from None


@dataclass(frozen=True)
class StoredRun:
    folder: Path
    config: dict | None  # meta 'config' (None: never written)
    generations: int  # completed generations


def stored_run(folder: Path) -> StoredRun:
    """A run folder's stored config and completed generations; UsageError when its database
    cannot be read.  Opened read-write (never created) so that SQLite can roll back the hot
    journal a kill -9 during a commit leaves, as RunDatabase would."""
    import sqlite3

    db = folder / "run.sqlite"
    try:
        conn = sqlite3.connect(f"file:{db.absolute()}?mode=rw", uri=True, timeout=30)
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            meta = conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone() if "meta" in tables else None
            done = conn.execute("SELECT COUNT(*) FROM generations").fetchone()[0] if "generations" in tables else 0
        finally:
            conn.close()
        config = json.loads(meta[0]) if meta is not None else None
    except (sqlite3.Error, json.JSONDecodeError) as e:
        raise UsageError(f"{db} is not a readable run database ({e})") from None
    return StoredRun(folder, config, int(done))


def _remove_run_files(folder: Path) -> None:
    for name in ("run.sqlite", "run.sqlite-journal", "run.sqlite-wal", "run.sqlite-shm"):
        (folder / name).unlink(missing_ok=True)
    shutil.rmtree(folder / "checkpoint", ignore_errors=True)


def save_checkpoint(folder: Path, generation: int, state: dict) -> None:
    """Orbax checkpoint of the run's array state, written after the generation's commit."""
    import orbax.checkpoint as ocp

    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"gen-{generation:06d}"
    if target.exists():
        shutil.rmtree(target)
    ocp.PyTreeCheckpointer().save(target.absolute(), {k: np.asarray(v) for k, v in state.items()})
    for old in sorted(folder.glob("gen-*"))[:-2]:  # keep the newest two
        shutil.rmtree(old, ignore_errors=True)


def latest_checkpoint(folder: Path) -> tuple[int, dict] | None:
    import orbax.checkpoint as ocp

    for path in sorted(folder.glob("gen-*"), reverse=True):
        try:
            state = ocp.PyTreeCheckpointer().restore(path.absolute())
            return int(path.name.split("-")[1]), {k: np.asarray(v) for k, v in state.items()}
        except Exception:  # a partial or corrupt checkpoint: try the previous one
            continue
    return None


# ---- the evolutionary loop ---------------------------------------------------------------------


PROGRESS_EVERY_S = 10.0  # longest silence inside a generation
ETA_WINDOW = 5  # recent generations the ETA is measured over


class Progress:
    """Progress lines on stderr: one per generation, and inside a long generation one every
    PROGRESS_EVERY_S seconds with the evaluations done of its total (generation 0 of the
    paper's main job takes minutes).  The ETA comes from the time per body of the last
    ETA_WINDOW generations, leaving out generation 0 once a later one is measured (it has
    the whole initial population and the compiles), not from the average since the start."""

    def __init__(self, label: str, total_generations: int, quiet: bool, bodies_per_generation: int = 1, clock=time.perf_counter):
        self.label, self.total, self.quiet = label, total_generations, quiet
        self.bodies_per_generation = bodies_per_generation
        self.clock = clock
        self.recent: deque = deque(maxlen=ETA_WINDOW)  # (generation, wall_s, bodies)
        self.generation, self.planned, self.evaluated_now = 0, 0, 0
        self.started = self.last_line = clock()
        self.first = True

    def start_generation(self, generation: int, planned_evaluations: int) -> None:
        self.generation, self.planned, self.evaluated_now = generation, planned_evaluations, 0
        self.started = self.last_line = self.clock()
        if self.first and not self.quiet:  # the slowest one (compiles; generation 0: the whole population)
            print(f"[{self.label}] gen {generation}/{self.total}: {planned_evaluations:,} evaluations to do ...", file=sys.stderr, flush=True)
        self.first = False

    def evaluated(self, n: int) -> None:
        """``n`` more evaluations of the current generation are done."""
        self.evaluated_now += n
        now = self.clock()
        if self.quiet or now - self.last_line < PROGRESS_EVERY_S:
            return
        self.last_line = now
        pct = 100 * self.evaluated_now / max(1, self.planned)
        print(f"[{self.label}] gen {self.generation}/{self.total}: {self.evaluated_now:,}/{self.planned:,} evaluations ({pct:.0f}%) "
              f"in {_hms(now - self.started)}", file=sys.stderr, flush=True)

    def eta(self, generation: int) -> float | None:
        """Seconds left after ``generation``, from recent generations' seconds per body."""
        later = [r for r in self.recent if r[0] > 0]
        window = later or list(self.recent)
        if not window:
            return None
        per_body = sum(w for _, w, _ in window) / max(1, sum(b for _, _, b in window))
        return per_body * self.bodies_per_generation * max(0, self.total - generation)

    def update(self, generation: int, evaluations: int, best: float, mean: float, evals_per_s: float,
               wall_s: float | None = None, bodies: int | None = None) -> None:
        if wall_s is None:
            wall_s = self.clock() - self.started
        self.recent.append((generation, wall_s, bodies or self.bodies_per_generation))
        if self.quiet:
            return
        eta = self.eta(generation)
        print(
            f"[{self.label}] gen {generation}/{self.total} | evals {evaluations:,} | best {best:.3f} m mean {mean:.3f} m "
            f"| {evals_per_s:.1f} evals/s | {wall_s:.1f} s | ETA {_hms(eta) if eta is not None else '?'}",
            file=sys.stderr,
            flush=True,
        )


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def generation_rng(seed: int, generation: int) -> np.random.Generator:
    return np.random.default_rng([seed, generation, 0x45A])


def evaluations_per_body(learn: C.LearnConfig) -> int:
    return 1 if learn.learner == "evosearch" else learn.budget


@dataclass
class GenerationPlan:
    """A run's next generation before learning: its new bodies and where they came from."""

    generation: int
    rng: np.random.Generator  # the generation's EA stream; survivor selection draws from it next
    bodies: list[Body]
    meta: list[tuple]  # per body: (parent1 id, parent2 id, mutation, bound_hit)
    keys: np.ndarray  # per body learning key, [n, 2]


def plan_generation(run: RunState) -> GenerationPlan:
    """The initial population (generation 0) or the offspring of the current population."""
    from mjxevo.evolve import initial_population, make_offspring
    from mjxevo.lifetime import body_keys

    cfg, generation = run.cfg, run.next_generation
    rng = generation_rng(cfg.seed, generation)
    if generation == 0:
        bodies = initial_population(rng, cfg.evolve.population, cfg.body, cfg.control.n_controllers)
        meta = [(None, None, "initial", False)] * len(bodies)
    else:
        fitness = np.array([m.fitness for m in run.population])
        offspring = make_offspring(
            rng, [m.body for m in run.population], fitness, cfg.body, cfg.evolve,
            mutate_genes=cfg.learn.learner == "evosearch",
        )
        meta = [(run.population[o.parents[0]].id, run.population[o.parents[1]].id, o.mutation, o.bound_hit) for o in offspring]
        bodies = [o.body for o in offspring]
    return GenerationPlan(generation, rng, bodies, meta, body_keys(cfg.seed, generation, len(bodies)))


def evaluate_group(backend, runs: list[RunState], plans: list[GenerationPlan], on_evaluated=None) -> list[list]:
    """Learn every new body of every run in one batched pass; outcomes per run."""
    from mjxevo.lifetime import learn_bodies

    bodies = [b for plan in plans for b in plan.bodies]
    keys = np.concatenate([plan.keys for plan in plans])
    context = [m.body for run in runs for m in run.population]
    outcomes = learn_bodies(backend, bodies, keys, runs[0].cfg.learn, context, on_evaluated=on_evaluated)
    out, start = [], 0
    for plan in plans:
        out.append(outcomes[start : start + len(plan.bodies)])
        start += len(plan.bodies)
    return out


@dataclass
class GenerationRecord:
    """A learned generation as the database stores it (`RunDatabase.commit_generation`)."""

    generation: int
    rows: list[dict]
    population_ids: list[int]
    stats: dict


def record_generation(run: RunState, plan: GenerationPlan, outcomes: list, backend_name: str | list[str]) -> GenerationRecord:
    """Select survivors and advance the run in memory; returns what to write.  ``backend_name``:
    the simulator of every body, or one per body (`row_backends`: a hybrid's placement)."""
    from mjxevo.evolve import select_survivors
    from mjxevo.lifetime import write_back

    cfg, generation = run.cfg, plan.generation
    new_members, rows = [], []
    names = [backend_name] * len(plan.bodies) if isinstance(backend_name, str) else backend_name
    for body, (p1, p2, mutation, bound_hit), o, simulator in zip(plan.bodies, plan.meta, outcomes, names):
        stored_body = write_back(body, o.params) if cfg.learn.lamarckian else body
        member = Member(run.next_id, stored_body, o.fitness, tuple(float(v) for v in o.params))
        run.next_id += 1
        new_members.append(member)
        rows.append({
            "id": member.id, "generation": generation, "parent1": p1, "parent2": p2, "mutation": mutation,
            "genotype": stored_body.to_json(), "n_modules": body.n_modules, "n_hinges": body.n_hinges,
            "learn_dim": int(len(o.params)), "fitness": o.fitness, "n_evaluations": int(len(o.samples_y)),
            "learned_params": [float(v) for v in o.params], "nonfinite": o.nonfinite,
            "backend": simulator,
            "samples": [(float(y), [float(v) for v in x]) for x, y in zip(o.samples_x, o.samples_y)],
        })
    if generation == 0:
        population = new_members
    else:
        pool = run.population + new_members
        chosen = select_survivors(plan.rng, np.array([m.fitness for m in pool]), cfg.evolve.population, cfg.evolve.survivor_tournament)
        population = [pool[i] for i in chosen]
    run.population = population
    run.evaluations += sum(r["n_evaluations"] for r in rows)
    run.bodies += len(rows)
    run.next_generation = generation + 1
    fit = np.array([m.fitness for m in population])
    stats = {
        "evaluations": run.evaluations, "bodies": run.bodies,
        "best_fitness": float(fit.max()), "mean_fitness": float(fit.mean()), "median_fitness": float(np.median(fit)),
        "bound_hits": int(sum(m[3] for m in plan.meta)), "nonfinite": int(sum(r["nonfinite"] for r in rows)),
    }
    return GenerationRecord(generation, rows, [m.id for m in population], stats)


def commit_generation(run: RunState, plan: GenerationPlan, outcomes: list, backend_name: str | list[str], timing: dict, checkpoint_state: dict) -> None:
    """Record the generation, write it in one transaction, then checkpoint.

    The checkpoint (`backend_state`: the array state a resumed run needs) follows the
    commit, so a kill in between only costs the generation, which a resume recomputes.
    """
    write_generation(run.db, run.checkpoint_dir, record_generation(run, plan, outcomes, backend_name), timing, checkpoint_state)


def write_generation(db, checkpoint_dir: Path, record: GenerationRecord, timing: dict, checkpoint_state: dict) -> None:
    """The generation's transaction, then its checkpoint (in this order: see `commit_generation`)."""
    db.commit_generation(record.generation, record.rows, record.population_ids, record.stats, timing)
    save_checkpoint(checkpoint_dir, record.generation, checkpoint_state)


def step_generation(backend, runs: list[RunState], progress: Progress | None) -> None:
    """Advance every run (all at the same generation) by one generation and commit it."""
    generation = runs[0].next_generation
    t0 = time.perf_counter()
    compiles0 = backend.compiles
    plans = [plan_generation(run) for run in runs]
    if progress is not None:
        progress.start_generation(generation, sum(len(p.bodies) for p in plans) * evaluations_per_body(runs[0].cfg.learn))
    outcomes = evaluate_group(backend, runs, plans, None if progress is None else progress.evaluated)
    wall = time.perf_counter() - t0
    n_evals_all = sum(len(o.samples_y) for outs in outcomes for o in outs)
    timing = {"wall_s": wall, "evals_per_s": n_evals_all / max(wall, 1e-9), "compiles": backend.compiles - compiles0}
    names = row_backends(backend, [b for plan in plans for b in plan.bodies], backend.batch_size)
    start = 0
    for run, plan, outs in zip(runs, plans, outcomes):
        n = len(plan.bodies)
        commit_generation(run, plan, outs, names if isinstance(names, str) else names[start : start + n], timing, backend_state(backend, generation))
        start += n
    if progress is not None:
        best = max(max(m.fitness for m in r.population) for r in runs)
        mean = float(np.mean([np.mean([m.fitness for m in r.population]) for r in runs]))
        progress.update(generation, sum(r.evaluations for r in runs), best, mean, n_evals_all / max(wall, 1e-9),
                        time.perf_counter() - t0, sum(len(p.bodies) for p in plans))


def row_backends(backend, bodies: list[Body], chunk: int) -> str | list[str]:
    """The simulator of each body when handles of ``chunk`` bodies were prepared from
    ``bodies`` in order: a hybrid backend's placement (GPU or MuJoCo C), else its name."""
    placement = getattr(backend, "placement", None)
    if placement is None:
        return backend.name
    from mjxevo.lifetime import chunk_slices

    return [name for part in chunk_slices(len(bodies), chunk) for name in placement(bodies[part])]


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


# ---- which backend: as asked, as stored, or calibrated (mjxevo.sim.calibrate) -----------------------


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


def run_group(runs_cfg: list[RunConfig], out: Path, resume: bool, workers: int | None = None, quiet: bool = False, devices: int | None = None) -> list[RunState]:
    """Run (or resume) several runs that share the same learning budget and terrain."""
    from mjxevo.sim import make_backend

    batch_size = runs_cfg[0].evolve.offspring * len(runs_cfg)
    runs_cfg = decide_backends(runs_cfg, [out / cfg.name for cfg in runs_cfg], batch_size, [batch_size], out, workers, quiet)
    first = runs_cfg[0]
    runs: list[RunState] = []
    try:
        for cfg in runs_cfg:
            runs.append(RunState(cfg, out / cfg.name, resume, cfg.backend, quiet))
        settings = sim_settings(first)
        try:
            backend = make_backend(first.backend, settings, batch_size=batch_size, workers=workers, devices=devices, gpu_share=first.gpu_share)
        except ValueError as e:
            raise UsageError(str(e)) from None
    except BaseException:
        for r in runs:
            r.db.close()
        raise
    if not quiet:
        for r in runs:
            if r.done:
                print(f"{r.cfg.name}: complete ({r.next_generation} generations); a larger --generations extends it", file=sys.stderr)
            elif r.next_generation > 0:
                print(f"resuming {r.folder} from generation {r.next_generation} (of {r.cfg.generations})", file=sys.stderr)
    restore_backend(backend, next((r.checkpoint for r in runs if r.checkpoint is not None), None))
    label = f"{first.terrain.name} B{first.learn.budget} {len(runs)} run{'s' if len(runs) > 1 else ''}"
    progress = Progress(label, first.generations, quiet, batch_size)
    try:
        while not all(r.done for r in runs):
            g = min(r.next_generation for r in runs if not r.done)
            step_generation(backend, [r for r in runs if r.next_generation == g and not r.done], progress)
        from mjxevo.audit import at_end  # each finished run's physics audit, on the backend's MuJoCo C pool

        at_end(runs, [backend] * len(runs), workers, quiet)
    finally:
        backend.close()
        for r in runs:
            r.db.close()
    return runs


# ---- --resume: the runs a folder holds, with their stored configs ------------------------------


def resume_configs(a: argparse.Namespace) -> tuple[list[RunConfig], dict]:
    """The runs in --out to continue, each with its stored config and the values the command
    line gives (which must agree with it, except a larger --generations), and host options.
    Never a new run."""
    req = read_request(a)
    out = a.out
    folders = sorted(p.parent for p in out.glob("*/run.sqlite")) if out.is_dir() else []
    if not folders:
        deeper = sorted(p.parent.parent for p in out.glob("*/*/run.sqlite")) if out.is_dir() else []
        hint = (f"; it is a study folder: `python -m mjxevo.study {out / 'study.toml'} --out {out}` resumes it" if (out / "study.toml").exists()
                else f"; give a folder of runs such as --out {deeper[0]}" if deeper else "")
        raise UsageError(f"--resume: nothing to resume in {out} (no run folder with a run.sqlite){hint}; "
                         "--resume never starts a run: run without it to start one")
    stored = [stored_run(f) for f in folders]
    for st in stored:
        if st.config is None:
            raise UsageError(f"--resume: {st.folder} holds no stored config (it was killed before its first generation): run its command again without --resume")
        if st.config.get("config_version") != C.CONFIG_VERSION:
            raise UsageError(f"--resume: {st.folder} was written by config version {st.config.get('config_version')}, this mjxevo reads version {C.CONFIG_VERSION}")
    pick_c = req.controllers.value if req.controllers else None
    pick_s = req.seeds.value if req.seeds else None
    chosen = [st for st in stored if (pick_c is None or st.config["control"]["n_controllers"] in pick_c)
              and (pick_s is None or st.config["seed"] in pick_s)]
    have = {(st.config["control"]["n_controllers"], st.config["seed"]) for st in stored}
    wanted = [(c, s) for c in (pick_c or sorted({c for c, _ in have})) for s in (pick_s or sorted({s for _, s in have}))]
    absent = [f"c{c}-s{s}" for c, s in wanted if (c, s) not in have] if (pick_c or pick_s) else []
    if absent or not chosen:
        raise UsageError(f"--resume: {out} holds no run {', '.join(absent) or 'of the asked ones'} (it holds {', '.join(st.folder.name for st in stored)}); "
                         "--resume never starts a run: start new ones with another --out")
    configs, differences = [], {}
    for st in chosen:
        base = {k: v for k, v in st.config.items() if k not in DERIVED_CONFIG_KEYS}
        values = _with_values(base, req)
        cfg = _build(values, req, st.config["control"]["n_controllers"], st.config["seed"])
        # auto keeps what the run was decided with (mjxevo.sim.calibrate.decide: stored first)
        asked = dict(cfg.deterministic_dict(), backend=st.config["backend"] if cfg.backend == "auto" else cfg.backend)
        if st.generations > 0:  # a run with no completed generation may start again with anything
            for d in config_differences(st.config, asked):
                path = tuple(d.split(":")[0].split("."))
                differences.setdefault(f"{d} ({req.label(path)})" if path in req.values else d, []).append(st.folder.name)
        configs.append(cfg)
    if differences:
        listed = "; ".join(f"{d}" + (f" [{', '.join(names)}]" if len(names) < len(chosen) else "") for d, names in differences.items())
        raise UsageError(f"--resume: {out} holds runs with a different config: {listed}; "
                         "leave these flags out (--resume --out DIR alone continues with the stored config) or choose another --out")
    return configs, req.host


def _shared_settings(cfg: RunConfig) -> str:
    """What runs of one lockstep group must share (all but seed, controller count and length)."""
    d = cfg.deterministic_dict()
    d.pop("seed"), d.pop("generations"), d["evolve"].pop("generations"), d["control"].pop("n_controllers")
    return json.dumps(d, sort_keys=True)


def resume_groups(configs: list[RunConfig]) -> list[list[RunConfig]]:
    groups: dict[str, list[RunConfig]] = {}
    for cfg in configs:
        groups.setdefault(_shared_settings(cfg), []).append(cfg)
    return list(groups.values())


# ---- the end of a run ------------------------------------------------------------------------------


def summary_lines(runs: list[RunState], out: Path) -> list[str]:
    """What a run leaves: per run its best body (in m) and database; then the next commands."""
    from mjxevo.analysis.data import best_individual, load_run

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
