"""A study file and the groups it makes: its keys, their checks, and each group's config.

Owns the reading of a study's TOML (shared keys, ``[[experiment]]`` tables, the envs and
budgets that make one group each), the `Group`s it plans (each group's settings written
as the --config file ``python -m mjxevo.run`` reads, so that a group's runs are exactly
the runs that command makes), and the tiny TOML writer those settings are written with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from mjxevo.run.cli import build_parser as run_parser
from mjxevo.run.config import SECTION_TYPES, TOP_LEVEL_FILE_KEYS, UsageError, configs_from_args, read_toml

STUDY_KEYS = {"name", "description", "envs", "budgets", "experiment"}
EXPERIMENT_KEYS = {"envs", "budgets", "label"}
# Keys run.py reads from a --config file that the study sets per group itself.
_PER_GROUP = {"env", "budget", "seed"}


class _Text:
    """What ``run.load_config_file`` needs of a path: read_text() and a name for messages."""

    def __init__(self, text: str, name: str):
        self.text, self.name = text, name

    def read_text(self) -> str:
        return self.text

    def __str__(self) -> str:
        return self.name

    __fspath__ = __str__


# ---- a tiny TOML writer (the config dicts are scalars, lists and nested tables) --------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def to_toml(data: dict, prefix: str = "") -> str:
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}.{k}" if prefix else k
        out += f"\n\n[{name}]\n" + to_toml(v, name)
    return out.strip() + "\n"


# ---- study -> groups -----------------------------------------------------------------------------


@dataclass
class Group:
    name: str  # folder under --out
    env: str
    budget: int
    settings: dict  # a run.py --config dict
    runs: list  # list[RunConfig]
    workers: int | None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _as_list(value, key: str, where: str) -> list:
    if isinstance(value, (str, int)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, list) or not value:
        raise UsageError(f"{where}: {key} must be a non-empty list, e.g. {key} = [\"flat\", \"hills\"]" if key == "envs" else f"{where}: {key} must be a non-empty list of integers, e.g. {key} = [1, 30, 50]")
    return value


def load_study(path: Path) -> dict:
    return read_toml(Path(path), str(path), "study file", "a study .toml file")


def plan_study(data: dict, source: str = "study", overrides: dict | None = None) -> list[Group]:
    """Validate a study dict and expand it into groups of RunConfigs (via run.configs_from_args).
    ``overrides``: run keys set in every group over the file's (the command line's --audit)."""
    run_keys = TOP_LEVEL_FILE_KEYS | set(SECTION_TYPES)
    allowed = (run_keys - _PER_GROUP) | STUDY_KEYS
    for key in data:
        if key not in allowed:
            raise UsageError(f"{source}: unknown key {key!r}; allowed: {', '.join(sorted(allowed))}")
    shared = {k: v for k, v in data.items() if k not in STUDY_KEYS}
    experiments = data.get("experiment", [{}])
    if not isinstance(experiments, list) or not all(isinstance(e, dict) for e in experiments) or not experiments:
        raise UsageError(f"{source}: 'experiment' must be an array of tables ([[experiment]])")
    exp_allowed = (run_keys - _PER_GROUP) | EXPERIMENT_KEYS
    groups: list[Group] = []
    seen: dict[str, str] = {}
    for n, exp in enumerate(experiments):
        where = f"{source} [[experiment]] #{n + 1}" if "experiment" in data else source
        for key in exp:
            if key not in exp_allowed:
                raise UsageError(f"{where}: unknown key {key!r}; allowed: {', '.join(sorted(exp_allowed))}")
        envs = _as_list(exp.get("envs", data.get("envs", ["flat"])), "envs", where)
        budgets = _as_list(exp.get("budgets", data.get("budgets", [30])), "budgets", where)
        label = str(exp.get("label", ""))
        merged = _merge(shared, {k: v for k, v in exp.items() if k not in EXPERIMENT_KEYS})
        for table, key, study_key in (("learn", "budget", "budgets"), ("terrain", "name", "envs")):
            if isinstance(merged.get(table), dict) and key in merged[table]:
                raise UsageError(f"{where}: [{table}] {key}: a study sets it per group; give {study_key} = [...] instead")
        for env in envs:
            for budget in budgets:
                if isinstance(budget, bool) or not isinstance(budget, int):
                    raise UsageError(f"{where}: budgets: {budget!r} is not an integer")
                settings = {"env": env, "budget": budget, **merged, **(overrides or {})}
                name = f"{label}{env}-b{budget}"
                ns = run_parser().parse_args([])
                ns.config = _Text(to_toml(settings), f"{where} (env {env}, budget {budget})")
                runs, host = configs_from_args(ns)  # its errors name the study file and the group
                if name in seen:
                    raise UsageError(f"{where}: group {name!r} is already made by {seen[name]}; give the experiment a distinct label")
                seen[name] = where
                groups.append(Group(name, str(env), int(budget), settings, runs, host["workers"]))
    return groups
