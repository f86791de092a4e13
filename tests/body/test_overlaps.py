"""Interpenetration at rest (SPEC 1: modules may not overlap) and robot self-collision.

A hinge is 0.0837 m from slot to slot, longer than a 0.0603 m grid cell, so bodies on
distinct cells can still have boxes of separate rigid parts inside each other.  With
self-collision on (the default) such a body would start in deep contact, so the EA
operators treat it like an occupied cell: not possible (docs/design.md).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from mjxevo.body import random_body
from mjxevo.body.genotype import Body
from mjxevo.body.layout import layout, rest_overlaps
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, EvolveConfig, TerrainConfig
from mjxevo.evolve import crossover_with_bounds, initial_population, mutate

BODY = BodyConfig()
GEOM = BODY.geometry


def _robot_contact_depths(body: Body, body_cfg: BodyConfig = BODY) -> list[float]:
    """Depths (m) of robot-robot contacts MuJoCo C finds at rest (the body as exported)."""
    m = mujoco.MjModel.from_xml_string(body_to_mjcf(body, body_cfg, TerrainConfig("flat"), PHYSICS_PRESETS["fast"]))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    robot = m.geom_bodyid > 0
    return [-c.dist for c in d.contact[: d.ncon] if robot[c.geom1] and robot[c.geom2]]


def test_rest_overlaps_are_what_mujoco_collides_at_rest():
    """The layout's overlap test against MuJoCo C's own collision detection on the exported
    body (default config: self-collision on, parent filter on).  Catches: self-collision not
    exported (MuJoCo would find no robot contact), an overlap test that ignores the parent
    filter (about 1 body in 6 here has a hinge link overlapping its parent cluster, which
    MuJoCo skips), wrong box extents for rotated modules, a wrong depth."""
    rng = np.random.default_rng(0)
    overlapping = 0
    for _ in range(120):
        body = random_body(rng, int(rng.integers(5, 31)), 4)  # no geometry: cells only
        ours = rest_overlaps(layout(body, GEOM))
        depths = [d for d in _robot_contact_depths(body) if d > 1e-6]
        assert bool(ours) == bool(depths)
        if ours:
            overlapping += 1
            assert max(d for *_, d in ours) == pytest.approx(max(depths), abs=2e-5)
    assert overlapping >= 3  # the premise: cell-only bodies do interpenetrate (~4 % of them)


def test_self_collision_off_exports_no_robot_contacts():
    """The switch: with self_collision off the same overlapping bodies have no robot-robot
    contact (catches a switch that does nothing)."""
    rng = np.random.default_rng(0)
    off = dataclasses.replace(BODY, self_collision=False)
    bodies = (random_body(rng, int(rng.integers(5, 31)), 4) for _ in range(120))
    body = next(b for b in bodies if rest_overlaps(layout(b, GEOM)))
    assert _robot_contact_depths(body) and not _robot_contact_depths(body, off)


def test_ea_operators_never_make_bodies_that_interpenetrate():
    """Initial bodies, add mutations and crossovers (with the body config's geometry) never
    interpenetrate at rest, where the same draws by cells alone do.  Catches an operator that
    does not pass the geometry, or a crossover that prunes only by cells."""
    rng = np.random.default_rng(1)
    big = dataclasses.replace(BODY, initial_modules_min=20, initial_modules_max=30)
    pop = initial_population(rng, 60, big, n_controllers=4)
    assert not any(rest_overlaps(layout(b, GEOM)) for b in pop)
    cells_only = [random_body(rng, int(rng.integers(20, 31)), 4) for _ in range(60)]
    assert sum(bool(rest_overlaps(layout(b, GEOM))) for b in cells_only) >= 3

    add_only = dataclasses.replace(EvolveConfig(), p_add=1.0, p_remove=0.0, p_switch=0.0)
    grown = 0
    for body in pop:
        child, name, _ = mutate(rng, body, dataclasses.replace(big, max_modules=40), add_only)
        assert name == "add" and not rest_overlaps(layout(child, GEOM))
        grown += child.n_modules == body.n_modules + 1
    assert grown >= 50  # adds do happen (most bodies have some possible add)

    made_overlap = 0
    for k in range(0, 60, 2):
        a, b = pop[k], pop[k + 1]
        state = rng.bit_generator.state
        (ca, cb), _ = crossover_with_bounds(rng, a, b, None, GEOM)
        assert not rest_overlaps(layout(ca, GEOM)) and not rest_overlaps(layout(cb, GEOM))
        assert ca.is_valid(None, GEOM) and cb.is_valid(None, GEOM)
        rng.bit_generator.state = state  # the same draws, pruned by cells only
        (ra, rb), _ = crossover_with_bounds(rng, a, b, None)
        made_overlap += bool(rest_overlaps(layout(ra, GEOM))) + bool(rest_overlaps(layout(rb, GEOM)))
    assert made_overlap >= 1  # the premise: cell-only crossovers of these parents do interpenetrate


def test_is_valid_with_geometry_rejects_interpenetration():
    rng = np.random.default_rng(0)
    body = next(b for b in (random_body(rng, int(rng.integers(5, 31)), 4) for _ in range(300)) if rest_overlaps(layout(b, GEOM)))
    assert body.is_valid(30) and not body.is_valid(30, GEOM)
