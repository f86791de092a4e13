"""Read run databases of a study folder (read-only sqlite3; no pandas, no JAX)."""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

GEN_COLUMNS = ("generation", "evaluations", "bodies", "best_fitness", "mean_fitness", "median_fitness", "bound_hits", "nonfinite")


@dataclass
class RunData:
    """One run: where it is, what it is (from meta 'config') and its generations table."""

    path: Path  # the run folder
    name: str  # path relative to the study folder, e.g. "hills-b30/c4-s2"
    config: dict
    gens: dict[str, np.ndarray] = field(default_factory=dict)  # column -> array over generations

    @property
    def env(self) -> str:
        return self.config["terrain"]["name"]

    @property
    def budget(self) -> int:
        return int(self.config["learn"]["budget"])

    @property
    def controllers(self) -> int:
        return int(self.config["control"]["n_controllers"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def expected_generations(self) -> int:
        """Generations after the initial one the run was configured for (the run has this + 1 rows when done)."""
        return int(self.config["generations"])

    @property
    def done_generations(self) -> int:
        return int(len(self.gens.get("generation", ())))

    @property
    def complete(self) -> bool:
        return self.done_generations >= self.expected_generations + 1

    @property
    def experiment(self) -> tuple[str, int, int]:
        return (self.env, self.budget, self.controllers)


def connect_ro(db_path: Path) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{Path(db_path).absolute()}?mode=ro", uri=True, timeout=10)


def load_run(run_dir: Path, root: Path | None = None) -> RunData | None:
    """A run folder's data, or None when it has no readable database with a config."""
    db = Path(run_dir) / "run.sqlite"
    if not db.exists():
        return None
    try:
        conn = connect_ro(db)
        try:
            row = conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()
            if row is None:
                return None
            config = json.loads(row[0])
            rows = conn.execute(f"SELECT {', '.join(GEN_COLUMNS)} FROM generations ORDER BY generation").fetchall()
        finally:
            conn.close()
    except (sqlite3.Error, json.JSONDecodeError):
        return None
    gens = {c: np.array([r[i] for r in rows], dtype=float) for i, c in enumerate(GEN_COLUMNS)}
    for c in ("generation", "evaluations", "bodies", "bound_hits", "nonfinite"):
        if np.isfinite(gens[c]).all():
            gens[c] = gens[c].astype(np.int64)
    name = str(Path(run_dir).relative_to(root)) if root is not None else Path(run_dir).name
    return RunData(Path(run_dir), name, config, gens)


def find_runs(root: Path) -> list[RunData]:
    """Every run under a study folder (any depth), sorted by experiment and seed."""
    root = Path(root)
    runs = [r for p in sorted(root.rglob("run.sqlite")) if (r := load_run(p.parent, root)) is not None]
    return sorted(runs, key=lambda r: (r.env, r.budget, r.controllers, r.seed, r.name))


def best_individual(run: RunData) -> dict | None:
    """The run's fittest individual ever evaluated (lowest id on ties)."""
    conn = connect_ro(run.path / "run.sqlite")
    try:
        row = conn.execute(
            "SELECT id, generation, fitness, n_modules, n_hinges FROM individuals WHERE fitness IS NOT NULL "
            "ORDER BY fitness DESC, id ASC LIMIT 1"
        ).fetchone()
    finally:
        conn.close()
    if row is None:
        return None
    return {"individual_id": int(row[0]), "generation": int(row[1]), "fitness": float(row[2]), "n_modules": row[3], "n_hinges": row[4]}
