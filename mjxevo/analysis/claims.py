"""The paper's claims (SPEC 7), judged on figure 3's values under one physics or another.

SPEC 7: "on hills, B=1 vs B=50 p < 0.05 and B=1 vs B=30 p < 0.01 after 100,000 evaluations;
on flat, little difference".  The paper (section Results) finds learning better on hills, so
a hills claim holds where the two-sided test gives p below its level *and* the larger
budget's median is the higher; "little difference" on flat is read as the same two pairs
not differing at p < 0.05.  The groups are figure 3's (each budget's runs, controller counts
and repetitions pooled, as the paper's figures pool them), the test the report's two-sided
Mann-Whitney U (`scipy.stats.mannwhitneyu`, the Wilcoxon rank-sum test; exact for small
samples without ties).

A claim cannot be judged where a group has no runs, where the runs are short of the
evaluation count (figure 3 then falls back to a smaller count), or where its n cannot
reach its level at all (`smallest_p`: two-sided, 5 against 5 cannot go below 2/252 = 0.0079).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.analysis.stats import mannwhitney_p, smallest_p


@dataclass(frozen=True)
class Claim:
    env: str
    budget_a: int
    budget_b: int
    differ: bool  # True: the budgets differ (the larger one better); False: little difference
    level: float  # the p-value's level

    @property
    def text(self) -> str:
        if self.differ:
            return (f"{self.env}: B={self.budget_a} vs B={self.budget_b} differ at p < {self.level:g}, "
                    f"B={self.budget_b} higher")
        return f"{self.env}: little difference between B={self.budget_a} and B={self.budget_b} (p >= {self.level:g})"


CLAIMS = (
    Claim("hills", 1, 50, True, 0.05),
    Claim("hills", 1, 30, True, 0.01),
    Claim("flat", 1, 50, False, 0.05),
    Claim("flat", 1, 30, False, 0.05),
)


def judge(claim: Claim, xa, xb, short: str | None = None) -> dict:
    """One claim on one physics: its groups' n and medians, p, the smallest p their n can
    reach, and whether it holds (True / False; None: cannot be judged, ``why`` says why).
    ``short``: why figure 3's values are not at the claims' evaluation count (None: they are)."""
    xa, xb = np.asarray(xa, dtype=float), np.asarray(xb, dtype=float)
    out = {"n_a": int(len(xa)), "n_b": int(len(xb)), "median_a": None, "median_b": None, "p": None, "smallest_p": None,
           "holds": None, "why": None}
    missing = [f"B={b}" for b, x in ((claim.budget_a, xa), (claim.budget_b, xb)) if len(x) == 0]
    if missing:
        out["why"] = f"no runs of {' and '.join(missing)} on {claim.env}"
        return out
    out.update(median_a=float(np.median(xa)), median_b=float(np.median(xb)), p=mannwhitney_p(xa, xb),
               smallest_p=smallest_p(len(xa), len(xb)))
    if short is not None:
        out["why"] = short
    elif out["smallest_p"] >= claim.level:
        out["why"] = (f"{len(xa)} vs {len(xb)} runs cannot reach p < {claim.level:g} "
                      f"(smallest possible p {out['smallest_p']:.2g})")
    elif claim.differ:
        out["holds"] = bool(out["p"] < claim.level and out["median_b"] > out["median_a"])
        if out["p"] < claim.level and not out["holds"]:
            out["why"] = f"they differ, but B={claim.budget_a} is higher"
    else:
        out["holds"] = bool(out["p"] >= claim.level)
    return out


def values_of(at: dict, env: str, budget: int) -> list[float]:
    """Figure 3's values (each run's population mean) of one terrain and budget."""
    group = at.get("values", {}).get(env, {})
    vals = group.get(budget, group.get(str(budget), []))
    return [v["mean_fitness"] for v in vals]


def short_of(at: dict) -> str | None:
    """Why figure 3's values are not at the claims' evaluation count (None: every run reached it)."""
    if at.get("effective") is None:
        return "no run has a finished generation"
    if at["effective"] < at["target"]:
        return f"runs short of {at['target']:,.0f} evaluations (figure 3 taken at {at['effective']:,.0f})"
    return None


def claims_table(at_run: dict, at_reference: dict, claims=CLAIMS) -> list[dict]:
    """One row per claim: the claim, its judgement on figure 3's values under the run's physics
    (``at_run``, `fitness_at_evaluations`) and under ``reference`` (``at_reference``: the same
    shape, each run's population mean re-scored), and whether the two agree (None unless both
    are judged)."""
    rows = []
    for c in claims:
        run = judge(c, values_of(at_run, c.env, c.budget_a), values_of(at_run, c.env, c.budget_b), short_of(at_run))
        ref = judge(c, values_of(at_reference, c.env, c.budget_a), values_of(at_reference, c.env, c.budget_b), short_of(at_reference))
        if ref["why"] is None and ref["holds"] is None and at_reference.get("why"):
            ref["why"] = at_reference["why"]
        agree = None if run["holds"] is None or ref["holds"] is None else run["holds"] == ref["holds"]
        rows.append({"claim": c.text, "env": c.env, "budget_a": c.budget_a, "budget_b": c.budget_b, "differ": c.differ,
                     "level": c.level, "evaluations": at_run.get("target"), "run": run, "reference": ref, "agree": agree})
    return rows
