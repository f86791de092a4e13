"""python -m mjxevo.report STUDY_DIR --out REPORT_DIR: figures, report.md and report.json.

    python -m mjxevo.report study/ --out report/

Reads every ``run.sqlite`` under STUDY_DIR (read-only; the study may still be running) and
writes into REPORT_DIR:

- ``fitness_curves.png``: mean population fitness against bodies evaluated and against
  function evaluations, mean ± std over all runs of a budget (controller counts pooled,
  as in the paper's figure 2), one column per terrain;
- ``fitness_curves_by_controllers.png``: the same per (budget, controllers) experiment;
- ``boxplot_evaluations.png``: each run's population mean fitness at the first generation
  with >= 100,000 function evaluations, per budget and terrain (figure 3); when some run
  has fewer, at the largest count every run reached (report.md says which); drawn twice:
  under the run's physics and with the same populations re-scored under ``reference``
  (`mjxevo.rescore`: stored by each run at its end; re-scored here, on MuJoCo C, for a
  generation no run stored, under the ``--audit`` rules below; ``rescore-cache.json``);
- ``report.md``: first, the paper's claims (SPEC 7), one row each, judged under both
  physics (`mjxevo.analysis.claims`); then the above plus rank tests between budgets per
  terrain under both physics (Mann-Whitney U and Wilcoxon rank-sum, two-sided, with the
  smallest p their n can reach), the best body per experiment, runs missing or unfinished,
  and the physics audit per experiment (`mjxevo.audit`: how much fitness each run's final
  top 10 keep under the reference physics, how their ranks agree, what that cost); a
  finished run without a stored audit (older, or killed during it) is audited here on MuJoCo
  C, with ``--audit all`` an unfinished run's current population too (``--audit off``: the
  stored audits only; ``audit-cache.json`` keeps the report's audits for the next report);
- ``report.json``: every number of report.md.

Missing runs are those a ``STUDY_DIR/study.toml`` (written by ``python -m mjxevo.study``)
asks for but which have no database; without that file only unfinished runs are listed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mjxevo import analysis as A
from mjxevo import study as S
from mjxevo.audit import REPORT_MODES
from mjxevo.audit_report import markdown as audit_markdown
from mjxevo.audit_report import study_audit
from mjxevo.rescore_report import cost as rescore_cost
from mjxevo.rescore_report import reference_at
from mjxevo.run import UsageError, check_folder, make_folder  # one kind of bad-input error for every command

EXIT_USAGE = 2
_BUDGET_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
CURVES_TITLE = "mean population fitness, mean ± std over the runs of a budget B"
CURVES_BY_EXPERIMENT_TITLE = "mean population fitness per experiment (budget B, controller sets C), mean ± std over its runs"
# What the figures' symbols mean, written in every figure (it must read on its own).
LEGEND_NOTE = "B: learning budget (controller evaluations per body's learning; B=1: one random controller, no learning)   C: controller parameter sets per body"



def expected_runs(study_dir: Path) -> list[str] | None:
    """Run names (group/cN-sS) the study file in the folder asks for; None without one."""
    path = study_dir / "study.toml"
    if not path.exists():
        return None
    try:
        groups = S.plan_study(S.load_study(path), str(path))
    except Exception as e:  # a broken study.toml: report what there is
        print(f"warning: {path}: {e}; missing runs are not listed", file=sys.stderr)
        return None
    return [f"{g.name}/{cfg.name}" for g in groups for cfg in g.runs]


def _json_values(at: dict) -> dict:
    """Figure 3's values with string budgets (JSON keys)."""
    return {**at, "values": {env: {str(b): v for b, v in d.items()} for env, d in at["values"].items()}}


def compute(study_dir: Path, target: float = A.PAPER_EVALUATIONS, audit: str = "on", workers: int | None = None,
            audit_cache: Path | None = None, rescore_cache: Path | None = None) -> tuple[dict, list]:
    runs = A.find_runs(study_dir)
    expected = expected_runs(study_dir)
    names = {r.name for r in runs}
    missing = [n for n in expected if n not in names] if expected is not None else None
    with_data = [r for r in runs if r.done_generations > 0]
    at = A.fitness_at_evaluations(with_data, target)
    at_reference = reference_at(with_data, at, audit, workers, rescore_cache, quiet=False)
    result = {
        "study": str(study_dir),
        "n_runs_found": len(runs),
        "n_runs_expected": None if expected is None else len(expected),
        "missing_runs": missing,
        "incomplete_runs": [{"run": r.name, "generations_done": r.done_generations, "generations_expected": r.expected_generations + 1}
                            for r in runs if not r.complete],
        "experiments": A.experiment_settings(runs),
        "runs": [A.run_summary(r) for r in runs],
        "curves_by_budget": {env: {str(b): c for b, c in d.items()} for env, d in A.curves_by_budget(with_data).items()},
        "curves_by_experiment": {env: {f"b{b}-c{c}": v for (b, c), v in d.items()} for env, d in A.curves_by_experiment(with_data).items()},
        "claims": A.claims_table(at, at_reference),
        "fitness_at_evaluations": _json_values(at),
        "fitness_at_evaluations_reference": _json_values(at_reference),
        "rank_tests": A.rank_tests(at),
        "rank_tests_reference": A.rank_tests(at_reference),
        "rescore_cost": rescore_cost(with_data),
        "best_per_experiment": A.best_per_experiment(with_data),
        "physics": physics_of(runs),
    }
    result["audit"] = study_audit(with_data, audit, workers, audit_cache, quiet=False)
    return result, with_data


def physics_of(runs: list) -> list[dict]:
    """Distinct physics (preset and its values, robot self-collision) over the runs, with counts."""
    seen: dict[str, dict] = {}
    for r in runs:
        settings = r.config.get("physics_settings") or {"name": r.config.get("physics")}
        entry = {"preset": settings.get("name"), "settings": settings, "self_collision": r.config.get("body", {}).get("self_collision")}
        key = json.dumps(entry, sort_keys=True)
        seen.setdefault(key, {**entry, "runs": 0})["runs"] += 1
    return list(seen.values())


def describe_physics(p: dict) -> str:
    s = p["settings"]
    if "timestep" not in s:  # written before the preset's values were stored (config version < 3)
        values = "values not stored"
    else:
        values = (f"{s['timestep'] * 1e3:g} ms {s['integrator']}, {s['solver']} {s['iterations']} iterations "
                  f"(line search {s['ls_iterations']}), tolerance {s['tolerance']:g}, {s['cone']} cone")
    collision = {True: "on", False: "off", None: "not stored"}[p["self_collision"]]
    return f"preset `{p['preset']}` ({values}); robot self-collision {collision}; {p['runs']} run{'s' if p['runs'] != 1 else ''}"


# ---- plotting ------------------------------------------------------------------------------------


def _plt():
    try:
        import matplotlib  # heavy (~1 s): loaded late on purpose, only when figures are drawn
    except ImportError:
        raise UsageError("matplotlib is not installed (a dependency of mjxevo: pip install -e . installs it; or pip install matplotlib)") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the Agg backend is chosen (late, as above)

    return plt


def curves_figure(curves: dict, title: str):
    plt = _plt()
    envs = sorted(curves)
    fig, axes = plt.subplots(2, len(envs), figsize=(6 * len(envs), 8), squeeze=False)
    for j, env in enumerate(envs):
        for i, (xkey, xlabel) in enumerate((("bodies", "bodies (morphologies) evaluated"), ("evaluations", "function evaluations"))):
            ax = axes[i][j]
            for k, (label, c) in enumerate(curves[env].items()):
                x, m, s = (np.array(c[key]) for key in (xkey, "mean", "std"))
                colour = _BUDGET_COLOURS[k % len(_BUDGET_COLOURS)]
                ax.plot(x, m, label=label, color=colour)
                ax.fill_between(x, m - s, m + s, color=colour, alpha=0.2)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("mean population fitness (m)")
            ax.set_title(env)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle(title)
    _footnote(fig)
    return fig


def _footnote(fig) -> None:
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.text(0.5, 0.01, LEGEND_NOTE, ha="center", va="bottom", fontsize=8, wrap=True)


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=100)
    _plt().close(fig)


def boxes_figure(at: dict, at_reference: dict | None = None):
    """Figure 3: per terrain, each budget's runs' population mean fitness; with
    ``at_reference`` a second row, the same populations re-scored under ``reference``, on the
    same y scale as the first (so the two physics compare at a glance)."""
    plt = _plt()
    envs = sorted(at["values"])
    rows = [("run's physics", at)] + ([("reference (MuJoCo C, 1 ms RK4)", at_reference)] if at_reference is not None else [])
    fig, axes = plt.subplots(len(rows), max(1, len(envs)), figsize=(max(7, 5 * len(envs)), 4.5 * len(rows)), squeeze=False,
                             sharey="col")
    for i, (physics, data) in enumerate(rows):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            budgets = sorted(at["values"][env], key=int)
            group = data["values"].get(env, {})
            values = [[v["mean_fitness"] for v in group.get(b, [])] for b in budgets]
            ax.boxplot([v if v else [np.nan] for v in values])
            ax.set_xticks(range(1, len(budgets) + 1), [f"B={b}\nn={len(d)}" for b, d in zip(budgets, values)])
            ax.set_xlabel("learning budget B (n: runs in the box)")
            ax.set_title(f"{env}, {physics}")
            ax.set_ylabel("population mean fitness (m)")
            ax.grid(alpha=0.3)
    eff = at["effective"]
    fig.suptitle(f"mean fitness of the generation after {eff:,.0f} function evaluations" if eff is not None else "no data")
    _footnote(fig)
    return fig


# ---- markdown --------------------------------------------------------------------------------------


def _f(v, digits=4) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e-3 and v != 0 else f"{v:.{digits}f}"
    return str(v)


def markdown(res: dict) -> str:
    L = [f"# Study report: {res['study']}", ""]
    exp = res["n_runs_expected"]
    L.append(f"Runs found: {res['n_runs_found']}" + (f" of {exp} the study asks for." if exp is not None else " (no study.toml: the expected runs are unknown)."))
    if res["missing_runs"]:
        L.append(f"\n**Missing runs ({len(res['missing_runs'])})**, no database yet: " + ", ".join(res["missing_runs"]))
    if res["incomplete_runs"]:
        L.append(f"\n**Unfinished runs ({len(res['incomplete_runs'])})**: " + ", ".join(
            f"{r['run']} ({r['generations_done']}/{r['generations_expected']} generations)" for r in res["incomplete_runs"]))
    if not res["missing_runs"] and not res["incomplete_runs"]:
        L.append("\nEvery run is complete." if exp is not None else "\nEvery run found is complete.")
    L += claims_markdown(res)
    L += ["", "## Experiments", "", "B: learning budget (evaluations per body's learning). C: controller parameter sets per body.", "",
          "| terrain | B | C | ground | physics preset | evaluation (s) | population | offspring | generations | learner | runs |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in res["experiments"]:
        L.append(f"| {e['env']} | {e['budget']} | {e['controllers']} | {e['terrain']} | {e['physics']} | {e['duration']:g} | {e['population']} | "
                 f"{e['offspring']} | {e['generations']} | {e['learner']} | {e['runs']} |")
    if len(res["physics"]) == 1:
        L += ["", f"Physics: {describe_physics(res['physics'][0])}."]
    else:
        L += ["", "Physics (the runs differ):", ""] + [f"- {describe_physics(p)}" for p in res["physics"]]
    L += ["", "## Mean population fitness (figure 2)", "",
          "Mean ± std (ddof = 1) over all runs of a budget (controller counts and repetitions pooled); "
          "where runs differ in length, each generation averages the runs that reached it.", "",
          "![fitness curves](fitness_curves.png)", "", "Per experiment (budget, controllers):", "",
          "![fitness curves per experiment](fitness_curves_by_controllers.png)", "",
          "| terrain | budget | runs | last generation | bodies | evaluations | mean fitness | std |", "|---|---|---|---|---|---|---|---|"]
    for env, d in res["curves_by_budget"].items():
        for b, c in d.items():
            L.append(f"| {env} | {b} | {c['n'][0]} | {c['generation'][-1]} | {c['bodies'][-1]:,.0f} | {c['evaluations'][-1]:,.0f} | {_f(c['mean'][-1])} | {_f(c['std'][-1])} |")
    at = res["fitness_at_evaluations"]
    ref = res["fitness_at_evaluations_reference"]
    L += ["", "## Fitness after a fixed number of function evaluations (figure 3)", "", f"{at['note']}.", "",
          "Top row: under the run's physics (the fitness evolution selected on). Bottom row: the same generation's population, "
          "every member with its learned controller, re-scored by MuJoCo C under `reference` (the authors' physics, 1 ms RK4; "
          "`mjxevo.rescore`)." + (f" Missing there: {ref['why']}." if ref.get("why") else ""), "",
          "![box plots](boxplot_evaluations.png)", "",
          "| terrain | budget | n | generations used | median | mean | min | max | n (reference) | median (reference) | mean (reference) |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for env, d in at["values"].items():
        for b, vals in d.items():
            x = np.array([v["mean_fitness"] for v in vals])
            y = np.array([v["mean_fitness"] for v in ref["values"].get(env, {}).get(b, [])], dtype=float)
            gens = sorted({v["generation"] for v in vals})
            L.append(f"| {env} | {b} | {len(x)} | {', '.join(map(str, gens))} | {_f(float(np.median(x)))} | {_f(float(x.mean()))} | "
                     f"{_f(float(x.min()))} | {_f(float(x.max()))} | {len(y)} | {_f(float(np.median(y)) if len(y) else None)} | "
                     f"{_f(float(y.mean()) if len(y) else None)} |")
    L += ["", "## Rank tests between budgets per terrain", "",
          "Two-sided, on the values of the box plots, under each physics. `scipy.stats.mannwhitneyu` (U) and `scipy.stats.ranksums` "
          "(the paper's Wilcoxon rank-sum, normal approximation, z). Smallest p: the lowest Mann-Whitney p the two groups' n "
          "can give at all (complete separation); a level below it cannot be reached by any result.", ""]
    for title, tests in (("Run's physics", res["rank_tests"]), ("Reference (re-scored)", res["rank_tests_reference"])):
        L += [f"{title}:", "", "| terrain | budgets | n | medians | Mann-Whitney U | p (MWU) | smallest p for n | rank-sum z | p (rank-sum) |",
              "|---|---|---|---|---|---|---|---|---|"]
        for t in tests:
            L.append(f"| {t['env']} | {t['budget_a']} vs {t['budget_b']} | {t['n_a']} vs {t['n_b']} | {_f(t['median_a'])} vs {_f(t['median_b'])} | "
                     f"{_f(t['mannwhitney_u'], 1)} | {_f(t['mannwhitney_p'])} | {_f(t['smallest_p'])} | {_f(t['ranksums_z'], 3)} | {_f(t['ranksums_p'])} |")
        L.append("")
    c = res["rescore_cost"]
    L += [f"Re-scoring cost: {c['runs']} runs stored complete re-scores ({c['members']} reference evaluations): "
          f"{_f(c['cpu_s_per_run'], 1)} CPU s per run, {_f(c['cpu_s_per_evaluation'], 3)} CPU s per reference evaluation"
          + (f"; this report re-scored {ref['computed_cpu_s']:.1f} CPU s more" if ref.get("computed_cpu_s") else "")
          + ". For paper.toml's populations (50 members; B=1 re-scores one generation, B=30 and B=50 two) bench/RESULTS.md "
          "(\"Whole populations under reference\") states the measured figure.",
          "", "## Best body per experiment", "", "Fittest body ever evaluated (render it with `python -m mjxevo.render STUDY/RUN --individual ID --out best.mp4`).", "",
          "| terrain | budget | controllers | fitness (m) | run | generation | individual id | modules | hinges |", "|---|---|---|---|---|---|---|---|---|"]
    for b in res["best_per_experiment"]:
        L.append(f"| {b['env']} | {b['budget']} | {b['controllers']} | {_f(b['fitness'])} | {b['run']} | {b['generation']} | {b['individual_id']} | {b['n_modules']} | {b['n_hinges']} |")
    L += ["", "## Runs", "", "| run | terrain | budget | controllers | seed | generations | evaluations | mean fitness | best fitness |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        f = r.get("final", {})
        L.append(f"| {r['run']} | {r['env']} | {r['budget']} | {r['controllers']} | {r['seed']} | {r['generations_done']}/{r['generations_expected']} | "
                 f"{f.get('evaluations', 0):,} | {_f(f.get('mean_fitness'))} | {_f(f.get('best_fitness'))} |")
    if "audit" in res:
        L += audit_markdown(res["audit"])
    return "\n".join(L) + "\n"


def _holds(side: dict) -> str:
    if side["holds"] is None:
        return f"not judged: {side['why']}"
    return ("yes" if side["holds"] else "no") + (f" ({side['why']})" if side["why"] else "")


def claims_markdown(res: dict) -> list[str]:
    """The claims table: one row per SPEC 7 claim, under the run's physics and under reference."""
    presets = ", ".join(sorted({p["preset"] or "?" for p in res["physics"]}))
    target = res["fitness_at_evaluations"]["target"]
    L = ["", "## The paper's claims (SPEC 7)", "",
         f"Judged on figure 3's values (each run's population mean fitness at its first generation with >= {target:,.0f} "
         "function evaluations; each budget's runs pooled over controller counts and repetitions, as in the paper's figures), "
         "two-sided Mann-Whitney U (the Wilcoxon rank-sum test). A hills claim holds where p is below its level and the larger "
         "budget's median is the higher (the paper: learning pays on hills); \"little difference\" on flat holds where the pair does "
         f"not differ at p < 0.05. Run physics: the runs' own (`{presets}`). Reference: the same populations re-scored by MuJoCo C "
         "under `reference`, the authors' physics."
         + ("" if target == A.PAPER_EVALUATIONS else f" **Judged at {target:,.0f} evaluations (--evaluations), not the paper's "
            f"{A.PAPER_EVALUATIONS:,}.**"), "",
         "| claim | n (run / reference) | medians, run physics (m) | medians, reference (m) | p, run physics | p, reference "
         "| smallest p for n | holds, run physics | holds, reference | physics agree |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for c in res["claims"]:
        run, ref = c["run"], c["reference"]
        agree = "n/a" if c["agree"] is None else ("yes" if c["agree"] else "**no**")
        L.append(f"| {c['claim']} | {run['n_a']} vs {run['n_b']} / {ref['n_a']} vs {ref['n_b']} "
                 f"| {_f(run['median_a'])} vs {_f(run['median_b'])} | {_f(ref['median_a'])} vs {_f(ref['median_b'])} "
                 f"| {_f(run['p'])} | {_f(ref['p'])} | {_f(run['smallest_p'])} | {_holds(run)} | {_holds(ref)} | {agree} |")
    return L


def write_report(study_dir: Path, out: Path, target: float = A.PAPER_EVALUATIONS, audit: str = "on", workers: int | None = None) -> dict:
    study_dir, out = Path(study_dir), Path(out)
    if not study_dir.is_dir():
        raise UsageError(f"{study_dir}: no such study folder")
    check_folder(out, "--out")
    if audit not in REPORT_MODES:
        raise UsageError(f"--audit {audit!r}: allowed {', '.join(REPORT_MODES)}")
    if not A.find_runs(study_dir):
        raise UsageError(f"{study_dir}: no run databases (run.sqlite) found")
    _plt()  # matplotlib missing: one line and exit 2 before any audit or re-score is computed
    make_folder(out, "--out")
    res, with_data = compute(study_dir, target, audit, workers, out / "audit-cache.json", out / "rescore-cache.json")
    by_budget = {env: {f"B={b}": c for b, c in d.items()} for env, d in res["curves_by_budget"].items()}
    by_exp = {env: {f"B={k.split('-')[0][1:]} C={k.split('-')[1][1:]}": c for k, c in d.items()} for env, d in res["curves_by_experiment"].items()}
    if with_data:
        _save(curves_figure(by_budget, CURVES_TITLE), out / "fitness_curves.png")
        _save(curves_figure(by_exp, CURVES_BY_EXPERIMENT_TITLE), out / "fitness_curves_by_controllers.png")
        _save(boxes_figure(res["fitness_at_evaluations"], res["fitness_at_evaluations_reference"]), out / "boxplot_evaluations.png")
    res["figures"] = sorted(p.name for p in out.glob("*.png"))
    (out / "report.json").write_text(json.dumps(res, indent=1, allow_nan=True))
    (out / "report.md").write_text(markdown(res))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjxevo.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", type=Path, help="study folder (python -m mjxevo.study --out)")
    p.add_argument("--out", type=Path, help="report folder (default STUDY/report)")
    p.add_argument("--evaluations", type=float, default=A.PAPER_EVALUATIONS, help="function evaluations for the box plots and rank tests (default 100000)")
    p.add_argument("--audit", default="on", help="on: audit here, on MuJoCo C, the finished runs that have no stored physics audit "
                   "(older runs, or killed during it), and re-score under reference the generation figure 3 uses where a finished run "
                   "stored none; all: also the unfinished runs (their current populations; figure 3's generation); off: only what the "
                   "runs stored (default on)")
    p.add_argument("--workers", type=int, help="MuJoCo C worker processes for that audit (default: all cores)")
    a = p.parse_args(argv)
    try:
        if a.evaluations <= 0:
            raise UsageError(f"--evaluations {a.evaluations}: must be > 0")
        if a.workers is not None and a.workers < 1:
            raise UsageError(f"--workers {a.workers}: must be >= 1")
        res = write_report(a.study, a.out or a.study / "report", a.evaluations, a.audit, a.workers)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    out = a.out or a.study / "report"
    missing = len(res["missing_runs"] or []) + len(res["incomplete_runs"])
    print(f"{out / 'report.md'}: {res['n_runs_found']} runs" + (f", {missing} missing or unfinished" if missing else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
