"""Every default the study depends on is SPEC's number (../shared/SPEC.md), written here as a
literal, never read from the config: a default edited in mjxevo/config.py, in the BO's own
dataclasses or in a function's keyword default fails here, where before it passed the suite.

The project follows the paper where the paper and the authors' code disagree (SPEC's
precedence, and its section 9: the authors' defects are not reproduced by default), so the
literals are the paper's: hills 0.35 m high (not the 0.1225 m simulated), initial bodies of
5-10 modules (not 10-19), a 0.250 kg core (not 0.705 kg), the 0.948 N m torque limit kept,
neighbours within grid Manhattan distance 2 (not child, parent and grandparent).  Where SPEC
gives no number (terrain extent, the BO's float32 jitter, the maximiser's own refinement),
the value is mjxevo's and its comment says so.

Checked failing, one at a time (default changed, this file run, default restored): the UCB
kappa 3 -> 2.5 (config.LearnConfig and learn.bo.BOConfig), the GP length scale 0.2 -> 0.3
(LearnConfig), the parent tournament 4 -> 3 (EvolveConfig), the add-mutation probability
0.2 -> 0.25 (EvolveConfig) and the hill height 0.35 -> 0.1225 (TerrainConfig); also kappa in
BOConfig alone and in acquisition.ucb's keyword default, the length scale in BOConfig and in
gp.fit's default, the survivor tournament and select_survivors' k, p_switch.
"""

import dataclasses
import inspect
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mjxevo import config as C

ROOT = Path(__file__).resolve().parents[1]


def _fields(obj) -> dict:
    """A dataclass instance's own fields (nested dataclasses left as they are)."""
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}


def _default(fn, name):
    return inspect.signature(fn).parameters[name].default


def test_module_geometry_is_revolve2_v1():
    """SPEC 1. Catches: any module size, mass, offset, joint limit, gain or touch-sensor value
    changed (e.g. the core's mass set to the authors' 0.705 kg of SPEC 9)."""
    assert _fields(C.ModuleGeometry()) == {
        "core_size": 0.089, "core_mass": 0.250,
        "brick_size": 0.0603, "brick_mass": 0.030,
        "hinge_frame_size": (0.018, 0.053, 0.0165891), "hinge_frame_mass": 0.011,
        "hinge_frame_offset": 0.009, "hinge_joint_offset": 0.034525,
        "servo1_size": (0.0583, 0.0512, 0.020), "servo1_mass": 0.058, "servo1_offset": 0.018,
        "servo2_size": (0.002, 0.053, 0.053), "servo2_mass": 0.020, "servo2_offset": 0.04815,
        "hinge_next_slot_offset": 0.04915,
        "joint_range": 1.047197551, "torque_limit": 0.948013269, "max_speed": 6.338968228,
        "armature": 0.02, "kp": 5.0, "kv": 0.05,
        "touch_half_size": 0.035, "touch_offset": 0.08,
    }
    g = C.ModuleGeometry()
    assert g.core_face_distance == 0.0445 and g.brick_face_distance == 0.03015
    # The hinge's three boxes add up to SPEC's 0.089 kg.
    assert math.isclose(g.hinge_frame_mass + g.servo1_mass + g.servo2_mass, 0.089)


def test_body_defaults():
    """SPEC 1 and 5. Catches: the initial sizes set to the authors' code's 10-19, a changed
    body-size bound, brick probability or self-collision switch."""
    body = C.BodyConfig()
    assert body.geometry == C.ModuleGeometry()
    assert {k: v for k, v in _fields(body).items() if k != "geometry"} == {
        "max_modules": 30,  # three times the largest initial body
        "initial_modules_min": 5, "initial_modules_max": 10,  # the paper (the code drew 10-19)
        "brick_probability": 0.5,
        "self_collision": True,  # the authors' run: on, except between parent and child
    }
    assert body.max_modules == 3 * body.initial_modules_max


def test_terrain_defaults_are_the_papers_hills():
    """SPEC 2 and 9. Catches: the hill height set to the 0.1225 m the authors simulated (or any
    other), a changed ridge period, base, first ridge or profile, a terrain shrunk."""
    t = C.TerrainConfig()
    assert _fields(t) == {
        "name": "flat",
        "hill_height": 0.35,  # the paper (the authors' run simulated 0.1225 m, SPEC 9)
        "hill_period": 2.0, "hill_base": 0.8, "first_ridge": 1.1, "hill_profile": "triangle",
        # mjxevo's (SPEC asks only that no robot walk off in 30 s): 20 m from the spawn each way.
        "length": 40.0, "width": 40.0, "grid_step": 0.1, "hill_geometry": "auto",
    }
    assert C.TERRAINS == ("flat", "hills")
    # The terrain those values build: a crest 0.35 m high 1.1 m ahead and every 2 m after it,
    # 0.8 m wide at its foot, flat ground between.
    from mjxevo.body.terrain import height_at

    hills = C.TerrainConfig(name="hills")
    np.testing.assert_allclose(height_at(hills, np.array([1.1, 3.1, 5.1, -1.1])), 0.35)
    np.testing.assert_allclose(height_at(hills, np.array([0.0, 0.7, 1.5, 2.1, 2.7])), 0.0, atol=1e-12)
    np.testing.assert_allclose(height_at(hills, np.array([0.9, 1.3])), 0.175)
    assert height_at(C.TerrainConfig(), np.array([1.1]))[0] == 0.0  # flat by default


def test_controller_defaults_and_gene_decoding():
    """SPEC 3. Catches: a changed frequency F, control rate, duration, genes per set,
    neighbour distance, or gene -> oscillator mapping."""
    assert _fields(C.ControlConfig()) == {
        "n_controllers": 1,  # C in {1, 4, 8}; a study sets it per run
        "genes_per_set": 5, "frequency_scale": 4.0, "control_dt": 0.05, "duration": 30.0,
        "neighbour_distance": 2,  # grid Manhattan distance (the authors' code: child, parent, grandparent)
    }
    assert C.ControlConfig().control_steps == 600
    from mjxevo.body.genotype import Body
    from mjxevo.control import control_step, decode_genes

    assert _default(Body.neighbour_matrix, "max_distance") == 2
    g = np.array([0.3, 0.25, 0.5, 0.75, 0.125])
    p = decode_genes(g)
    np.testing.assert_allclose([p.amplitude, p.phase_shift, p.touch_weight, p.neighbour_weight, p.touch_offset],
                               [0.3, 2 * np.pi * 0.25, 4 * 0.5 - 4, 4 * 0.75 - 4, 2 * np.pi * 0.125])
    # One step from phi = 0 without touch: theta = A sin(F P), phi += dt F.
    params = decode_genes(g[None, :])
    target, phase = control_step(np.zeros(1), np.zeros(1), params, np.zeros((1, 1), bool), C.ControlConfig(), 1.047197551)
    np.testing.assert_allclose(target, [0.3 * np.sin(4 * 2 * np.pi * 0.25)], atol=1e-12)
    np.testing.assert_allclose(phase, [0.05 * 4])
    # Touching: phi += dt F + dt s W sin(phi + O) (+ the neighbours' term, none here).
    _, phase = control_step(np.zeros(1), np.ones(1), params, np.zeros((1, 1), bool), C.ControlConfig(), 1.047197551)
    np.testing.assert_allclose(phase, [0.05 * 4 + 0.05 * (4 * 0.5 - 4) * np.sin(2 * np.pi * 0.125)])


def test_learning_defaults():
    """SPEC 4. Catches: the UCB kappa or the GP length scale changed in the config, in the BO's
    own config, or in a keyword default of the GP and the acquisition; Lamarckian inheritance
    on by default; a smaller random screen or perturbation set than the authors'."""
    assert _fields(C.LearnConfig()) == {
        "learner": "bo", "budget": 30, "kappa": 3.0, "length_scale": 0.2, "lamarckian": False,
        "n_random": 10_000, "n_perturb": 10_000,
    }
    from mjxevo.learn import acquisition, gp
    from mjxevo.learn.bo import BOConfig

    bo = BOConfig()
    assert (bo.budget, bo.kappa, bo.length_scale) == (30, 3.0, 0.2)
    assert bo.jitter == 1e-6  # mjxevo's: the float32 jitter of a noise-free GP (SPEC 4)
    m = acquisition.MaximiserConfig()
    assert (m.n_random, m.n_perturb, m.perturb_std) == (10_000, 10_000, 0.001)  # N(0, 0.001): a std
    assert m.n_random_starts == 10  # fresh starts, as the authors' 10 L-BFGS-B restarts
    assert bo.maximiser == m
    for fn in (acquisition.ucb, acquisition.maximise_ucb, acquisition.maximise_ucb_batch):
        assert _default(fn, "kappa") == 3.0, fn.__name__
    assert _default(gp.fit, "length_scale") == 0.2 and _default(gp.fit, "jitter") == 1e-6
    # Matern nu = 5/2 on the distance in length scales.
    r = np.array([0.0, 0.5, 2.0])
    np.testing.assert_allclose(np.asarray(gp.matern52(r)), (1 + np.sqrt(5) * r + 5 / 3 * r**2) * np.exp(-np.sqrt(5) * r), rtol=1e-6)
    # What a run hands the BO is those defaults.
    from mjxevo.lifetime import bo_config

    assert bo_config(C.LearnConfig()) == bo


def test_latin_hypercube_start():
    """SPEC 4: B/10 Latin-hypercube samples (3 for B=30, 5 for B=50), then BO; B=1 is one
    uniform sample without BO. Catches: a changed share of initial samples, or a start that is
    no Latin hypercube (one point per stratum in every real dimension)."""
    import jax

    from mjxevo.learn.bo import BOConfig, init

    assert {b: BOConfig(budget=b).n_init for b in (1, 30, 50)} == {1: 0, 30: 3, 50: 5}
    dims = np.array([5, 20, 40])  # k = 1, 4 and 8 parameter sets
    mask = np.arange(40)[None, :] < dims[:, None]
    design = np.asarray(init(jax.random.key(0), mask, BOConfig(budget=30)).initial_design)
    assert design.shape == (3, 3, 40)
    for body, d in enumerate(dims):
        strata = np.floor(design[body, :, :d] * 3).astype(int)
        assert all(sorted(col) == [0, 1, 2] for col in strata.T.tolist()), body
        assert np.all(design[body, :, d:] == 0.0)  # the body's unused dimensions


def test_evolution_defaults():
    """SPEC 5. Catches: a changed population, offspring count, tournament size (parents or
    survivors, in the config or an operator's keyword default), mutation probability,
    controller re-draw probability, or the paper's generation counts."""
    assert _fields(C.EvolveConfig()) == {
        "population": 50, "offspring": 10, "parent_tournament": 4, "survivor_tournament": 4,
        "p_add": 0.2, "p_remove": 0.2, "p_switch": 0.2, "switch_redraw_probability": 0.8,
        "generations": None,  # None: the paper's 9995 (B=1) / 495 (B=30, 50)
    }
    from mjxevo.evolve import operators
    from mjxevo.learn.evosearch import EVOSEARCH_SIGMA
    from mjxevo.run.config import RunConfig, default_generations

    assert {b: default_generations(b) for b in (1, 30, 50)} == {1: 9995, 30: 495, 50: 495}
    assert RunConfig().generations == 495
    assert _default(operators.select_parent_pairs, "n_pairs") == 5  # 5 pairs x 2 children = 10 offspring
    assert _default(operators.select_parent_pairs, "k") == 4
    assert _default(operators.select_survivors, "k") == 4
    # SPEC 8's evosearch: genes mutated with N(0, 0.1) noise.
    assert EVOSEARCH_SIGMA == 0.1
    assert _default(operators.mutate, "gene_sigma") == 0.1 and _default(operators.make_offspring, "gene_sigma") == 0.1
    # The evaluations per run SPEC 5 states: B x (50 + 10 x generations).
    assert {b: b * (50 + 10 * default_generations(b)) for b in (1, 30, 50)} == {1: 100_000, 30: 150_000, 50: 250_000}


def test_fitness_defaults():
    """SPEC 6. Catches: a changed fall threshold or spawn clearance (in the config or in the
    MJCF writer's keyword default)."""
    assert _fields(C.FitnessConfig()) == {"fall_z": -1.0, "spawn_clearance": 0.1}
    from mjxevo.body.mjcf import body_to_mjcf

    assert _default(body_to_mjcf, "clearance") == 0.1


def test_reference_physics_is_the_authors():
    """SPEC 6. Catches: any setting of the `reference` preset changed (timestep, integrator,
    solver, iterations, tolerance, cone), or a contact setting moved off MuJoCo's defaults."""
    ref = C.physics_preset("reference")
    assert _fields(ref) == {
        "name": "reference", "timestep": 0.001, "integrator": "RK4", "solver": "Newton",
        "iterations": 100, "tolerance": 1e-8, "cone": "pyramidal",
        # MuJoCo's defaults, which the authors' run had (SPEC gives no number for them).
        "ls_iterations": 50, "impratio": 1.0, "noslip_iterations": 0, "contact_timeconst": 0.0,
        # MJX-only slot caps; MuJoCo C ignores them.
        "max_contacts": 32, "max_geom_pairs": 128,
    }
    assert ref.substeps(0.05) == 50  # 30 s = 600 control steps of 50 physics steps
    assert C.PHYSICS_PRESETS["reference"] is ref


def test_paper_study_file_is_the_papers_grid():
    """SPEC 7 and 5. Catches: experiments/paper.toml running another grid, repetition count,
    population, offspring, duration or generation counts than the paper's."""
    study = tomllib.loads((ROOT / "experiments" / "paper.toml").read_text())
    assert (study["envs"], study["controllers"], study["seeds"]) == (["flat", "hills"], [1, 4, 8], "0-4")
    assert (study["population"], study["offspring"], study["duration"]) == (50, 10, 30.0)
    assert [(e["budgets"], e["generations"]) for e in study["experiment"]] == [([1], 9995), ([30, 50], 495)]
    assert "hill_height" not in study  # the default: the paper's 0.35 m


@pytest.mark.parametrize("name", ["kappa", "length_scale"])
def test_a_changed_learning_value_reaches_the_bo(name):
    """The config's learning values are the ones the BO runs with (not the BO's own defaults):
    catches a run that would keep kappa 3 / length scale 0.2 whatever the config says."""
    from mjxevo.lifetime import bo_config

    assert getattr(bo_config(dataclasses.replace(C.LearnConfig(), **{name: 0.7})), name) == 0.7
