"""Numbers of a study from its run databases (pure numpy/scipy/sqlite3; no plotting, no pandas)."""

from mjxevo.analysis.data import RunData, best_individual, connect_ro, find_runs, load_run
from mjxevo.analysis.stats import (
    PAPER_EVALUATIONS,
    best_per_experiment,
    curves_by_budget,
    curves_by_experiment,
    experiment_settings,
    fitness_at_evaluations,
    generation_at_evaluations,
    mean_std_curve,
    rank_tests,
    run_summary,
    terrain_description,
)

__all__ = [
    "PAPER_EVALUATIONS", "RunData", "best_individual", "best_per_experiment", "connect_ro", "curves_by_budget",
    "curves_by_experiment", "experiment_settings", "find_runs", "fitness_at_evaluations", "generation_at_evaluations", "load_run",
    "mean_std_curve", "rank_tests", "run_summary", "terrain_description",
]
