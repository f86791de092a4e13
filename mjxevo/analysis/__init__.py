"""Numbers of a study from its run databases (pure numpy/scipy/sqlite3; no plotting, no pandas)."""

from mjxevo.analysis.claims import CLAIMS, Claim, claims_table, judge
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
    smallest_p,
    terrain_description,
)

__all__ = [
    "CLAIMS", "Claim", "PAPER_EVALUATIONS", "claims_table", "judge", "smallest_p", "RunData", "best_individual", "best_per_experiment", "connect_ro", "curves_by_budget",
    "curves_by_experiment", "experiment_settings", "find_runs", "fitness_at_evaluations", "generation_at_evaluations", "load_run",
    "mean_std_curve", "rank_tests", "run_summary", "terrain_description",
]
