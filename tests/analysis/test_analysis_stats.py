"""mjxevo.analysis on synthetic runs: curves, fitness at N evaluations, rank tests."""

from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mjxevo import analysis as A
from mjxevo.analysis.data import RunData


def fake_run(env, budget, c, seed, means, expected=None, pop=4, off=2):
    g = np.arange(len(means))
    bodies = pop + off * g
    cfg = {"terrain": {"name": env, "hill_height": 0.35}, "learn": {"budget": budget, "learner": "bo"},
           "control": {"n_controllers": c}, "seed": seed, "generations": expected if expected is not None else len(means) - 1,
           "physics": "fast"}
    gens = {"generation": g, "bodies": bodies, "evaluations": budget * bodies, "mean_fitness": np.asarray(means, float),
            "best_fitness": np.asarray(means, float) + 1, "median_fitness": np.asarray(means, float)}
    return RunData(Path(f"/x/{env}-b{budget}/c{c}-s{seed}"), f"{env}-b{budget}/c{c}-s{seed}", cfg, gens)


def test_mean_std_curve_handles_unequal_lengths():
    runs = [fake_run("flat", 1, 1, 0, [0, 1, 2]), fake_run("flat", 1, 1, 1, [2, 3])]
    c = A.mean_std_curve(runs)
    assert c["n"] == [2, 2, 1]
    assert c["mean"] == [1.0, 2.0, 2.0]
    assert c["std"] == pytest.approx([np.std([0, 2], ddof=1), np.std([1, 3], ddof=1), 0.0])
    assert c["evaluations"] == [4.0, 6.0, 8.0]


def test_fitness_at_evaluations_uses_target_when_reached():
    runs = [fake_run("hills", 2, 1, s, [s, s + 1, s + 2, s + 3]) for s in range(3)]
    at = A.fitness_at_evaluations(runs, target=9)  # evaluations 8, 12, 16, 20 -> first >= 9 is generation 1
    assert at["effective"] == 9 and "every run reached" in at["note"]
    assert [v["generation"] for v in at["values"]["hills"][2]] == [1, 1, 1]
    assert [v["mean_fitness"] for v in at["values"]["hills"][2]] == [1, 2, 3]


def test_fitness_at_evaluations_falls_back_to_common_count():
    runs = [fake_run("hills", 1, 1, 0, [0, 1, 2]), fake_run("hills", 5, 1, 0, [5, 6, 7])]
    at = A.fitness_at_evaluations(runs, target=100_000)
    assert at["effective"] == 8  # B=1 ends at 4 + 2*2 = 8 evaluations; B=5 reaches 8 at generation 0 (20)
    assert at["values"]["hills"][1][0]["generation"] == 2 and at["values"]["hills"][5][0]["generation"] == 0
    assert "fewer than 100,000" in at["note"]


def test_rank_tests_against_scipy():
    rng = np.random.default_rng(0)
    runs = []
    data = {b: rng.normal(b / 10, 1, 5) for b in (1, 30, 50)}
    for b, xs in data.items():
        runs += [fake_run("hills", b, 1, s, [x]) for s, x in enumerate(xs)]
    tests = A.rank_tests(A.fitness_at_evaluations(runs, target=1))
    assert [(t["budget_a"], t["budget_b"]) for t in tests] == [(1, 30), (1, 50), (30, 50)]
    for t in tests:
        a, b = data[t["budget_a"]], data[t["budget_b"]]
        assert t["mannwhitney_p"] == pytest.approx(stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)
        assert t["ranksums_p"] == pytest.approx(stats.ranksums(a, b).pvalue)
        assert t["mannwhitney_u"] == pytest.approx(stats.mannwhitneyu(a, b).statistic)


def test_curves_pool_controllers_per_budget():
    runs = [fake_run("flat", 1, c, 0, [c, c]) for c in (1, 4, 8)] + [fake_run("hills", 1, 1, 0, [9, 9])]
    by_b = A.curves_by_budget(runs)
    assert by_b["flat"][1]["mean"] == [13 / 3, 13 / 3] and by_b["flat"][1]["n"] == [3, 3]
    assert set(A.curves_by_experiment(runs)["flat"]) == {(1, 1), (1, 4), (1, 8)}
    assert A.run_summary(runs[0])["complete"] is True
    assert fake_run("flat", 1, 1, 0, [0, 1], expected=5).complete is False
