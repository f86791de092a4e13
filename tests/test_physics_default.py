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


def test_default_preset_is_the_measured_closest():
    """Catches: a default changed (say back to `fast`) or a preset's values edited without the
    bench/evolved-fidelity.json measurement that justifies it."""
    result = json.loads((ROOT / "bench/evolved-fidelity.json").read_text())
    rows = [r for r in result["summary"] if r["preset"] != "reference" and r["runs"] >= MIN_RUNS]
    envs = {"flat", "hills"}
    total = {}
    for name in {r["preset"] for r in rows}:
        mine = [r for r in rows if r["preset"] == name]
        if {r["env"] for r in mine} == envs:
            total[name] = sum(sum(r["shortfall"].values()) for r in mine)
    assert len(total) >= 3, total  # several presets measured on both terrains
    closest = min(total, key=total.get)
    default = _settings(dataclasses.asdict(PHYSICS_PRESETS[DEFAULT_PHYSICS]))
    assert _settings(result["presets"][closest]) == default, (closest, total)
    # the literal choice, so that a silently retuned preset shows up here as well
    assert (default["timestep"], default["integrator"], default["solver"]) == (0.005, "Euler", "Newton")


def test_paper_study_states_its_physics():
    """Catches: experiments/paper.toml relying on whatever the default is (its physics must be
    explicit, and the default's) and not stating self-collision (issue 14)."""
    study = tomllib.loads((ROOT / "experiments/paper.toml").read_text())
    assert study["physics"] == DEFAULT_PHYSICS == "euler"
    assert study["body"]["self_collision"] is True
