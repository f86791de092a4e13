"""The default physics preset is the one the evolved-gait fidelity bench measured closest to the
authors' physics (issue 14), and what the paper's study file runs."""

import dataclasses
import json
import tomllib
from pathlib import Path

from mjxevo.config import DEFAULT_PHYSICS, PHYSICS_PRESETS, PhysicsConfig

ROOT = Path(__file__).resolve().parents[1]
MIN_RUNS = 5  # a preset judged on fewer runs per terrain is a screen, not a measurement


def _settings(physics: dict) -> dict:
    """A preset's settings; one a measurement predates (e.g. contact_timeconst) at its default."""
    defaults = {f.name: f.default for f in dataclasses.fields(PhysicsConfig) if f.default is not dataclasses.MISSING}
    return {k: v for k, v in {**defaults, **physics}.items() if k != "name"}


# The evolved-gait fidelity measurements the default is chosen from: issue 14's flat and paper's
# hills, issue 21's hills with the first crest 0.3 m ahead and 0.1225-m ridges (ridges the gaits use).
MEASUREMENTS = {"bench/evolved-fidelity.json": {"flat", "hills"}, "bench/ridge-reach-cpu.json": {"hills@0.3:0.1225"}}


def _summed_shortfalls() -> dict[tuple, dict[str, float]]:
    """{a preset's settings: {terrain: its summed shortfall from the goal}}, over the presets
    measured on MIN_RUNS runs or more (presets of several files matched by their settings, so
    that `f5-euler` of issue 14 and `euler` are one)."""
    out: dict[tuple, dict[str, float]] = {}
    for path, envs in MEASUREMENTS.items():
        result = json.loads((ROOT / path).read_text())
        for r in result["summary"]:
            if r["preset"] != "reference" and r["runs"] >= MIN_RUNS and r["env"] in envs:
                key = tuple(sorted(_settings(result["presets"][r["preset"]]).items()))
                out.setdefault(key, {})[r["env"]] = sum(r["shortfall"].values())
    return out


def test_default_preset_is_the_measured_closest():
    """Catches: a default changed (say back to `fast`) or a preset's values edited without the
    measurements that justify it, and a default chosen on some terrains only (issue 21: the
    closest by the shortfall summed over flat, the paper's hills and ridge-reach hills)."""
    envs = set().union(*MEASUREMENTS.values())
    total = {key: sum(per.values()) for key, per in _summed_shortfalls().items() if set(per) == envs}
    assert len(total) >= 3, total  # several presets measured on every terrain
    closest = min(total, key=total.get)
    default = _settings(dataclasses.asdict(PHYSICS_PRESETS[DEFAULT_PHYSICS]))
    assert dict(closest) == default, (dict(closest), sorted(total.values()))
    # the literal choice, so that a silently retuned preset shows up here as well
    assert (default["timestep"], default["integrator"], default["solver"]) == (0.005, "Euler", "Newton")


def test_paper_study_states_its_physics():
    """Catches: experiments/paper.toml relying on whatever the default is (its physics must be
    explicit, and the default's) and not stating self-collision (issue 14)."""
    study = tomllib.loads((ROOT / "experiments/paper.toml").read_text())
    assert study["physics"] == DEFAULT_PHYSICS == "euler"
    assert study["body"]["self_collision"] is True
