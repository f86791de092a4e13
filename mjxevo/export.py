"""python -m mjxevo.export STUDY_DIR --out study.csv: one tidy table of every run's generations.

    python -m mjxevo.export study/ --out study.csv
    python -m mjxevo.export study/ --out study.parquet --parquet          # needs pyarrow (mjxevo[parquet])
    python -m mjxevo.export study/ --out study.csv --individuals individuals.csv

Generations table: one row per (run, generation) with the experiment keys
``run, group, env, budget, controllers, seed, learner, hill_height, physics, duration`` (s per
evaluation), ``population, offspring`` followed by the
``generations`` columns (generation, evaluations, bodies, best/mean/median fitness,
bound_hits, nonfinite).  ``--individuals`` writes every evaluated body the same way (keys +
the individuals columns, genotype and learned_params as JSON text).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from mjxevo.analysis.data import GEN_COLUMNS, RunData, connect_ro, find_runs
from mjxevo.run import UsageError, check_output_file  # one kind of bad-input error for every command

EXIT_USAGE = 2
KEY_COLUMNS = ("run", "group", "env", "budget", "controllers", "seed", "learner", "hill_height", "physics", "duration", "population", "offspring")
IND_COLUMNS = ("id", "generation", "parent1", "parent2", "mutation", "n_modules", "n_hinges", "learn_dim", "fitness",
               "n_evaluations", "nonfinite", "backend", "genotype", "learned_params")


def run_keys(r: RunData) -> list:
    group = str(Path(r.name).parent) if Path(r.name).parent != Path(".") else ""
    return [r.name, group, r.env, r.budget, r.controllers, r.seed, r.config["learn"]["learner"],
            r.config["terrain"]["hill_height"] if r.env == "hills" else None, r.config["physics"],
            float(r.config["control"]["duration"]), int(r.config["evolve"]["population"]), int(r.config["evolve"]["offspring"])]


def generation_rows(runs: list[RunData]) -> tuple[list[str], list[list]]:
    header = [*KEY_COLUMNS, *GEN_COLUMNS]
    rows = []
    for r in runs:
        keys = run_keys(r)
        for g in range(r.done_generations):
            rows.append([*keys, *(r.gens[c][g].item() for c in GEN_COLUMNS)])
    return header, rows


def individual_rows(runs: list[RunData]) -> tuple[list[str], list[list]]:
    header = [*KEY_COLUMNS, *IND_COLUMNS]
    rows = []
    for r in runs:
        keys = run_keys(r)
        conn = connect_ro(r.path / "run.sqlite")
        try:
            for row in conn.execute(f"SELECT {', '.join(IND_COLUMNS)} FROM individuals ORDER BY id"):
                rows.append([*keys, *row])
        finally:
            conn.close()
    return header, rows


def write_table(path: Path, header: list[str], rows: list[list], parquet: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if parquet:
        try:
            import pyarrow as pa  # optional, heavy: loaded late on purpose, only for --parquet
            import pyarrow.parquet as pq
        except ImportError:
            raise UsageError("--parquet: pyarrow is not installed; pip install 'mjxevo[parquet]' (or write CSV)") from None
        columns = {h: [row[i] for row in rows] for i, h in enumerate(header)}
        pq.write_table(pa.table(columns), path)
        return
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def export(study: Path, out: Path, parquet: bool = False, individuals: Path | None = None) -> dict:
    if not Path(study).is_dir():
        raise UsageError(f"{study}: no such study folder")
    check_output_file(Path(out), "--out")
    if individuals is not None:
        check_output_file(Path(individuals), "--individuals")
    runs = find_runs(Path(study))
    if not runs:
        raise UsageError(f"{study}: no run databases (run.sqlite) found")
    header, rows = generation_rows(runs)
    write_table(Path(out), header, rows, parquet)
    info = {"runs": len(runs), "generation_rows": len(rows), "out": str(out)}
    if individuals is not None:
        h, r = individual_rows(runs)
        write_table(Path(individuals), h, r, parquet)
        info.update(individual_rows=len(r), individuals=str(individuals))
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjxevo.export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", type=Path, help="study folder (python -m mjxevo.study --out)")
    p.add_argument("--out", type=Path, required=True, help="output table (.csv, or .parquet with --parquet)")
    p.add_argument("--parquet", action="store_true", help="write Parquet (needs pyarrow) instead of CSV")
    p.add_argument("--individuals", type=Path, help="also write every evaluated body to this file (same format)")
    a = p.parse_args(argv)
    try:
        info = export(a.study, a.out, a.parquet, a.individuals)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(f"{a.out}: {info['generation_rows']} generation rows from {info['runs']} runs"
          + (f"; {a.individuals}: {info['individual_rows']} individuals" if a.individuals else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
