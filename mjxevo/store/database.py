"""One SQLite file per run: every individual, every learning sample, every population.

The tables and their columns: mjxevo.store.schema.

A generation is written by ``commit_generation`` in ONE transaction; a row in
``generations`` therefore means the generation is complete.  The file is opened with
``synchronous=FULL`` and a rollback journal (``journal_mode=DELETE``, the default; WAL
is available) so that a process killed at any moment leaves the last committed
generation intact: SQLite rolls the hot journal back on the next open.

Queries
-------
Fitness of the best body per generation (from the per-generation summary)::

    SELECT generation, best_fitness FROM generations ORDER BY generation;

The same from the raw tables (``BEST_PER_GENERATION_SQL``)::

    SELECT p.generation, MAX(i.fitness) AS best_fitness
    FROM population AS p JOIN individuals AS i ON i.id = p.individual_id
    GROUP BY p.generation ORDER BY p.generation;

Mean population fitness against function evaluations (the paper's plots)::

    SELECT evaluations, mean_fitness FROM generations ORDER BY generation;
"""

from __future__ import annotations

import csv
import json
import math
import os
import sqlite3
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Iterable

import numpy as np

import mjxevo
from mjxevo.store.schema import (
    AUDIT_COLUMNS,
    BEST_PER_GENERATION_SQL,
    DETERMINISTIC_TABLES,
    INDIVIDUAL_COLUMNS,
    RESCORE_COLUMNS,
    SCHEMA_SQL,
    SCHEMA_VERSION,
    STATS_COLUMNS,
    TABLES,
    TIMING_COLUMNS,
)

def _mjxevo_version() -> str:
    try:
        return version("mjxevo")
    except Exception:  # not installed (source checkout)
        return str(getattr(mjxevo, "__version__", "unknown"))


# The simulators whose versions a run's meta records (``mujoco_version``, ``mujoco_mjx_version``,
# ``warp_lang_version``): on 30-s evolved gaits MuJoCo 4.2 against 4.0.1 moves a fitness by up to
# 0.24 m (bench/RESULTS.md), so a run resumed on another version is not the uninterrupted one
# (mjxevo.run.state refuses that).  Read from the installed distributions' metadata: nothing is
# imported (warp-lang takes seconds to import and only the warp backend needs it).  JAX and jaxlib
# (the BO learners' numbers; XLA's code changes with them) are recorded too: a resume on others warns.
LIBRARIES = ("mujoco", "mujoco-mjx", "warp-lang", "jax", "jaxlib")


def version_key(library: str) -> str:
    """The meta key of a library's version: 'mujoco-mjx' -> 'mujoco_mjx_version'."""
    return library.replace("-", "_") + "_version"


def library_versions() -> dict[str, str]:
    """The meta keys and installed versions of ``LIBRARIES``; a library not installed (warp-lang
    is optional) has no key."""
    found = {}
    for library in LIBRARIES:
        try:
            found[version_key(library)] = version(library)
        except PackageNotFoundError:
            continue
    return found


def _json_floats(values: Any) -> str | None:
    """Canonical JSON of a float list: repr-exact floats, so equal arrays give equal text."""
    if values is None:
        return None
    if isinstance(values, str):
        return values
    return json.dumps([float(v) for v in np.asarray(values, dtype=float).ravel()])


def _real(x: Any) -> float | None:
    # SQLite stores NaN as NULL anyway; make that explicit and keep +-inf.
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


class RunDatabase:
    """A run's SQLite database. Use as a context manager or call ``close()``."""

    def __init__(self, path: str | os.PathLike, journal_mode: str = "DELETE", timeout: float = 30.0):
        if journal_mode.upper() not in ("DELETE", "WAL"):
            raise ValueError(f"journal_mode {journal_mode!r}: allowed DELETE, WAL")
        self.path = Path(path)
        # isolation_level=None: no implicit transactions; we issue BEGIN/COMMIT ourselves.
        self.conn = sqlite3.connect(str(self.path), timeout=timeout, isolation_level=None)
        try:
            self.conn.execute(f"PRAGMA journal_mode={journal_mode.upper()}")
            self.conn.execute("PRAGMA synchronous=FULL")
            self.conn.execute("PRAGMA foreign_keys=OFF")
            self._check_or_create_schema()
        except BaseException:
            self.conn.close()
            raise

    # ---- lifecycle -------------------------------------------------------------------
    def _check_or_create_schema(self) -> None:
        has_meta = self.conn.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'").fetchone()
        if has_meta:
            row = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            found = None if row is None else row[0]
            if found != str(SCHEMA_VERSION):
                raise ValueError(
                    f"{self.path}: database schema_version {found} but this mjxevo writes schema_version "
                    f"{SCHEMA_VERSION}; use a matching mjxevo version or a new database file"
                )
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            for stmt in SCHEMA_SQL.split(";"):
                if stmt.strip():
                    self.conn.execute(stmt)
            self.conn.execute(
                "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "RunDatabase":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- meta ------------------------------------------------------------------------
    def write_meta(self, config: str | dict | None = None, seed: int | None = None, **extra: Any) -> None:
        """Record the run's configuration, seed, the versions of mjxevo and of the simulators
        (`library_versions`; what this process has installed), and any extra keys, in one
        transaction."""
        items: dict[str, str] = {"mjxevo_version": _mjxevo_version(), **library_versions()}
        if config is not None:
            items["config"] = config if isinstance(config, str) else json.dumps(config, sort_keys=True)
        if seed is not None:
            items["seed"] = str(int(seed))
        items.update({k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in extra.items()})
        if "schema_version" in items:
            raise ValueError("schema_version is managed by RunDatabase")
        with self._transaction():
            self.conn.executemany("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", sorted(items.items()))

    def get_meta(self, key: str) -> str | None:
        row = self.conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else row[0]

    # ---- writing ---------------------------------------------------------------------
    def _transaction(self):
        db = self

        class _Tx:
            def __enter__(self):
                db.conn.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, exc, tb):
                db.conn.execute("COMMIT" if exc_type is None else "ROLLBACK")
                return False

        return _Tx()

    @staticmethod
    def _individual_row(ind: dict) -> tuple:
        unknown = set(ind) - set(INDIVIDUAL_COLUMNS) - {"samples"}
        if unknown:
            raise ValueError(f"unknown individual keys {sorted(unknown)}: allowed {', '.join(INDIVIDUAL_COLUMNS)}, samples")
        genotype = ind["genotype"]
        if not isinstance(genotype, str):
            genotype = genotype.to_json()  # a Body
        values = []
        for col in INDIVIDUAL_COLUMNS:
            v = genotype if col == "genotype" else ind.get(col)
            if col == "fitness":
                v = _real(v)
            elif col == "learned_params":
                v = _json_floats(v)
            elif v is not None and col in ("id", "generation", "parent1", "parent2", "n_modules", "n_hinges",
                                            "learn_dim", "n_evaluations", "nonfinite"):
                v = int(v)
            values.append(v)
        return tuple(values)

    @staticmethod
    def _sample_rows(ind_id: int, samples: Iterable) -> list[tuple]:
        rows = []
        for idx, s in enumerate(samples):
            if isinstance(s, dict):
                fit, params = s["fitness"], s.get("params")
            else:
                fit, params = s
            rows.append((int(ind_id), idx, _real(fit), _json_floats(params)))
        return rows

    def commit_generation(
        self,
        generation: int,
        new_individuals: list[dict],
        population_ids: list[int],
        stats: dict,
        timing: dict | None = None,
    ) -> None:
        """Write one generation atomically: its new individuals (+ their ``samples``), population, stats, timing.

        Individual dicts use the ``individuals`` column names; ``genotype`` may be a Body;
        an optional ``samples`` entry lists (fitness, params) pairs or dicts.  Missing
        ``best_fitness`` / ``mean_fitness`` / ``median_fitness`` in ``stats`` are computed
        from the population's stored fitness (NaN/NULL fitness counts as missing).
        Any exception rolls the whole generation back.
        """
        unknown = set(stats) - set(STATS_COLUMNS)
        if unknown:
            raise ValueError(f"unknown stats keys {sorted(unknown)}: allowed {', '.join(STATS_COLUMNS)}")
        if len(set(population_ids)) != len(population_ids):
            raise ValueError("population_ids contains duplicates")
        with self._transaction():
            for ind in new_individuals:
                self.conn.execute(
                    f"INSERT INTO individuals({', '.join(INDIVIDUAL_COLUMNS)}) "
                    f"VALUES ({', '.join('?' * len(INDIVIDUAL_COLUMNS))})",
                    self._individual_row(ind),
                )
                if ind.get("samples") is not None:
                    self.conn.executemany(
                        "INSERT INTO samples(individual_id, sample_index, fitness, params) VALUES (?, ?, ?, ?)",
                        self._sample_rows(ind["id"], ind["samples"]),
                    )
            self.conn.executemany(
                "INSERT INTO population(generation, individual_id, position) VALUES (?, ?, ?)",
                [(int(generation), int(i), pos) for pos, i in enumerate(population_ids)],
            )
            fits = {
                r[0]: r[1]
                for r in self.conn.execute(
                    "SELECT i.id, i.fitness FROM population p JOIN individuals i ON i.id = p.individual_id "
                    "WHERE p.generation = ?",
                    (int(generation),),
                )
            }
            if len(fits) != len(population_ids):
                missing = sorted(set(map(int, population_ids)) - set(fits))
                raise ValueError(f"generation {generation}: population ids {missing[:10]} are not stored individuals")
            f = np.array([v for v in fits.values() if v is not None], dtype=float)
            row = dict(stats)
            if f.size:
                row.setdefault("best_fitness", float(f.max()))
                row.setdefault("mean_fitness", float(f.mean()))
                row.setdefault("median_fitness", float(np.median(f)))
            values = [int(generation)] + [
                _real(row.get(c)) if c.endswith("fitness") else (None if row.get(c) is None else int(row[c]))
                for c in STATS_COLUMNS
            ]
            self.conn.execute(
                f"INSERT INTO generations(generation, {', '.join(STATS_COLUMNS)}) "
                f"VALUES ({', '.join('?' * (1 + len(STATS_COLUMNS)))})",
                values,
            )
            if timing is not None:
                unknown = set(timing) - set(TIMING_COLUMNS)
                if unknown:
                    raise ValueError(f"unknown timing keys {sorted(unknown)}: allowed {', '.join(TIMING_COLUMNS)}")
                self.conn.execute(
                    "INSERT INTO timing(generation, wall_s, evals_per_s, compiles) VALUES (?, ?, ?, ?)",
                    (int(generation), _real(timing.get("wall_s")), _real(timing.get("evals_per_s")),
                     None if timing.get("compiles") is None else int(timing["compiles"])),
                )

    def truncate_after(self, generation: int | None) -> None:
        """Delete every row of generations later than ``generation`` (None: delete all generations)."""
        g = -1 if generation is None else int(generation)
        with self._transaction():
            self.conn.execute(
                "DELETE FROM samples WHERE individual_id IN (SELECT id FROM individuals WHERE generation > ?)", (g,)
            )
            for table in ("individuals", "population", "generations", "timing", "audit", "audit_runs", "rescore", "rescore_runs"):
                self.conn.execute(f"DELETE FROM {table} WHERE generation > ?", (g,))

    def write_audit(self, generation: int, rows: list[dict], settings: dict, wall_s: float | None = None, workers: int | None = None) -> None:
        """Store the audit of ``generation`` (`mjxevo.audit`), replacing any earlier one of it, in one transaction."""
        for r in rows:
            unknown = set(r) - set(AUDIT_COLUMNS)
            if unknown:
                raise ValueError(f"unknown audit keys {sorted(unknown)}: allowed {', '.join(AUDIT_COLUMNS)}")
        with self._transaction():
            self.conn.execute("DELETE FROM audit WHERE generation = ?", (int(generation),))
            self.conn.execute("DELETE FROM audit_runs WHERE generation = ?", (int(generation),))
            self.conn.executemany(
                f"INSERT INTO audit(generation, {', '.join(AUDIT_COLUMNS)}) VALUES ({', '.join('?' * (1 + len(AUDIT_COLUMNS)))})",
                [(int(generation), int(r["individual_id"]), int(r["rank"]), *(_real(r.get(c)) for c in AUDIT_COLUMNS[2:])) for r in rows])
            self.conn.execute("INSERT INTO audit_runs(generation, settings, wall_s, workers) VALUES (?, ?, ?, ?)",
                              (int(generation), json.dumps(settings, sort_keys=True), _real(wall_s), None if workers is None else int(workers)))

    def plan_rescore(self, generation: int, purpose: str, members: int, settings: dict) -> None:
        """Record that ``generation``'s population of ``members`` is re-scored (`mjxevo.rescore`),
        and why; kept when already there (a resumed re-score keeps its plan and rows)."""
        with self._transaction():
            self.conn.execute("INSERT OR IGNORE INTO rescore_runs(generation, purpose, members, settings) VALUES (?, ?, ?, ?)",
                              (int(generation), purpose, int(members), json.dumps(settings, sort_keys=True)))

    def write_rescore_rows(self, generation: int, rows: list[dict]) -> None:
        """Store re-scored members of ``generation`` in one transaction; a member already
        stored keeps its row (each one is simulated once)."""
        for r in rows:
            unknown = set(r) - set(RESCORE_COLUMNS)
            if unknown:
                raise ValueError(f"unknown rescore keys {sorted(unknown)}: allowed {', '.join(RESCORE_COLUMNS)}")
        with self._transaction():
            self.conn.executemany(
                f"INSERT OR IGNORE INTO rescore(generation, {', '.join(RESCORE_COLUMNS)}) VALUES ({', '.join('?' * (1 + len(RESCORE_COLUMNS)))})",
                [(int(generation), int(r["individual_id"]), int(r["position"]), *(_real(r.get(c)) for c in RESCORE_COLUMNS[2:])) for r in rows])

    # ---- reading ---------------------------------------------------------------------
    def last_complete_generation(self) -> int | None:
        row = self.conn.execute("SELECT MAX(generation) FROM generations").fetchone()
        return None if row[0] is None else int(row[0])

    def _rows(self, sql: str, params: tuple = ()) -> list[dict]:
        cur = self.conn.execute(sql, params)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r)) for r in cur.fetchall()]

    def load_population(self, generation: int) -> list[dict]:
        """Individuals rows (dicts; ``learned_params`` decoded to a list) of a generation's population, in order."""
        rows = self._rows(
            f"SELECT {', '.join('i.' + c for c in INDIVIDUAL_COLUMNS)} FROM population p "
            "JOIN individuals i ON i.id = p.individual_id WHERE p.generation = ? ORDER BY p.position",
            (int(generation),),
        )
        for r in rows:
            if r["learned_params"] is not None:
                r["learned_params"] = json.loads(r["learned_params"])
        return rows

    def load_individual(self, individual_id: int) -> dict | None:
        rows = self._rows(
            f"SELECT {', '.join(INDIVIDUAL_COLUMNS)} FROM individuals WHERE id = ?", (int(individual_id),)
        )
        return rows[0] if rows else None

    def load_samples(self, individual_id: int) -> list[tuple[float | None, list[float]]]:
        return [
            (f, None if p is None else json.loads(p))
            for f, p in self.conn.execute(
                "SELECT fitness, params FROM samples WHERE individual_id = ? ORDER BY sample_index",
                (int(individual_id),),
            )
        ]

    def generation_stats(self) -> list[dict]:
        return self._rows("SELECT * FROM generations ORDER BY generation")

    def max_individual_id(self, up_to: int | None = None) -> int | None:
        """The largest individual id (``up_to``: of generations up to that one)."""
        row = self.conn.execute("SELECT MAX(id) FROM individuals WHERE generation <= ?", (1 << 62 if up_to is None else int(up_to),)).fetchone()
        return None if row[0] is None else int(row[0])

    def generation_row(self, generation: int) -> dict | None:
        """The ``generations`` row of one generation (None: not committed)."""
        rows = self._rows("SELECT * FROM generations WHERE generation = ?", (int(generation),))
        return rows[0] if rows else None

    def best_per_generation(self, from_population: bool = False) -> list[tuple[int, float | None]]:
        """(generation, best fitness): from ``generations``, or recomputed over population/individuals."""
        sql = BEST_PER_GENERATION_SQL if from_population else (
            "SELECT generation, best_fitness FROM generations ORDER BY generation"
        )
        return [(int(g), f) for g, f in self.conn.execute(sql)]

    # ---- export ----------------------------------------------------------------------
    def export_csv(self, out_dir: str | os.PathLike) -> dict[str, Path]:
        """One CSV per table (header row first) in ``out_dir``; returns {table: path}."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {}
        for table in TABLES:
            cur = self.conn.execute(f"SELECT * FROM {table} ORDER BY 1, 2" if table != "meta" else
                                    "SELECT * FROM meta ORDER BY key")
            path = out / f"{table}.csv"
            with open(path, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow([d[0] for d in cur.description])
                w.writerows(cur)
            paths[table] = path
        return paths

    def dump_deterministic(self) -> dict[str, list[tuple]]:
        """Sorted rows of every table except ``timing``: equal for two runs with one seed and config."""
        return {t: sorted(self.conn.execute(f"SELECT * FROM {t}").fetchall(), key=repr) for t in DETERMINISTIC_TABLES}


# Columns that measure the machine, not the study: left out where databases are compared.
TIMED_COLUMNS = frozenset(TIMING_COLUMNS) | {c for c in AUDIT_COLUMNS if c.endswith("_cpu_s")} | {"wall_s"}


def table_rows(path: str | os.PathLike, timing: bool = True) -> dict[str, list[tuple]]:
    """Every table of a database file, its rows sorted (``timing=False``: without
    `TIMED_COLUMNS`): two runs of one config and seed give equal dicts without timing, and a
    row a resume kept is in both with it.  Opened read-write, so that SQLite rolls back the
    hot journal a kill -9 mid-transaction left, as a resume would."""
    conn = sqlite3.connect(str(path))
    try:
        out = {}
        for (table,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name"):
            cols = [r[1] for r in conn.execute(f"PRAGMA table_info({table})") if timing or r[1] not in TIMED_COLUMNS]
            out[table] = sorted(conn.execute(f"SELECT {', '.join(cols)} FROM {table}").fetchall(), key=repr)
        return out
    finally:
        conn.close()


__all__ = [
    "TIMED_COLUMNS",
    "BEST_PER_GENERATION_SQL",
    "DETERMINISTIC_TABLES",
    "SCHEMA_SQL",
    "SCHEMA_VERSION",
    "TABLES",
    "RunDatabase",
    "table_rows",
]
