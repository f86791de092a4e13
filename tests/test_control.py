"""The controller against an independent, hand-written transcription of SPEC 3.

Nothing here is computed with mjxevo.control: the transcription below is written from the
SPEC text with scalar Python loops, literal constants and neighbour sets worked out by hand
for a body whose grid cells are known.  It is compared with `control_step` (NumPy and
jax.numpy, what the two backends trace), with the gene layout of `hinge_genes`, and with
the targets a MuJoCo C rollout really applied given the touch readings it really had.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjxevo.body.genotype import BRICK, CORE, HINGE, Body, Module
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig
from mjxevo.control import control_step, decode_genes, hinge_genes
from mjxevo.sim.backends.cpu import CpuJob, rollout

JOINT_RANGE = 1.047197551  # SPEC 1
DT, F = 0.05, 4.0  # SPEC 3: 20 Hz, F = 4


def spec3_step(phase: list[float], touch: list[float], genes: list[list[float]], neighbours: list[set[int]]):
    """SPEC 3, transcribed: per hinge i with genes g = (g0..g4):
    A = g0, P = 2 pi g1, W = 4 g2 - 4, W_N = 4 g3 - 4, O = 2 pi g4, F = 4;
    theta = A sin(phi + F P) clipped to the joint range;
    phi += dt F + dt s W sin(phi + O) + dt s_N W_N sin(phi + O),
    s = 1 when the hinge's touch reads > 0, s_N = 1 when a neighbour's does."""
    targets, new_phase = [], []
    for i, (phi, g) in enumerate(zip(phase, genes)):
        a, p, w, wn, o = g[0], 2 * math.pi * g[1], 4 * g[2] - 4, 4 * g[3] - 4, 2 * math.pi * g[4]
        theta = a * math.sin(phi + F * p)
        targets.append(min(max(theta, -JOINT_RANGE), JOINT_RANGE))
        s = 1.0 if touch[i] > 0 else 0.0
        s_n = 1.0 if any(touch[j] > 0 for j in neighbours[i]) else 0.0
        new_phase.append(phi + DT * F + DT * s * w * math.sin(phi + o) + DT * s_n * wn * math.sin(phi + o))
    return targets, new_phase


def _chain_body() -> Body:
    """Hinges at cells (1,0,0), (2,0,0), (3,0,0) (a chain out of the core's front) and
    (-1,0,0) (the back face), controllers 3, 1, 3, 0 of 4 sets; a brick on the left face."""
    core = Module(CORE)
    core.children["front"] = Module(HINGE, controller=3, children={"front": Module(HINGE, controller=1, children={"front": Module(HINGE, controller=3)})})
    core.children["back"] = Module(HINGE, controller=0)
    core.children["left"] = Module(BRICK)
    return Body(core, n_controllers=4)


# Manhattan distances between those cells, by hand: 1-2: 1, 1-3: 2, 2-3: 1, back-1: 2,
# back-2: 3, back-3: 4.  Neighbours are the other hinges within 2 (SPEC 3), in DFS order
# (front chain first, then back): hinge 0 (1,0,0), 1 (2,0,0), 2 (3,0,0), 3 (-1,0,0).
CHAIN_NEIGHBOURS = [{1, 2, 3}, {0, 2}, {0, 1}, {0}]


def test_neighbours_and_gene_layout_by_hand():
    """Catches a wrong neighbour distance (e.g. < 2 or Euclidean) and a gene layout that
    maps a hinge's controller index to the wrong slot of the learner's vector."""
    body = _chain_body()
    nb = body.neighbour_matrix(2)
    assert [set(np.flatnonzero(row)) for row in nb] == CHAIN_NEIGHBOURS
    learned = np.arange(15) / 100.0  # used sets sorted: 0 -> [0:5], 1 -> [5:10], 3 -> [10:15]
    genes = hinge_genes(body, learned)
    np.testing.assert_array_equal(genes, learned[[[10, 11, 12, 13, 14], [5, 6, 7, 8, 9], [10, 11, 12, 13, 14], [0, 1, 2, 3, 4]]])


# Touch patterns over the 4 hinges exercising s and s_N on and off: none; hinge 0 alone
# (its own s, and s_N for 1, 2, 3); hinge 3 alone (s_N for hinge 0 only); hinges 1 and 2
# (both terms for them, s_N for 0).
TOUCH = [[0, 0, 0, 0], [0.4, 0, 0, 0], [0, 0, 0, 2.0], [0, 1.0, 0.3, 0], [0.2, 0.2, 0.2, 0.2]]


@pytest.mark.parametrize("xp_name", ["numpy", "jax"])
def test_control_step_equals_spec3_transcription(xp_name):
    """200 steps with touch switching on and off.  Catches: a missing or mis-signed W / W_N
    term, O applied to theta instead of the feedback, s_N taken from the hinge itself or
    from all hinges, F P replaced by P, phase not starting at 0, no clipping."""
    if xp_name == "jax":
        import jax.numpy as xp

        import jax

        jax.config.update("jax_enable_x64", True)
    else:
        xp = np
    rng = np.random.default_rng(0)
    genes = rng.random((4, 5))
    genes[0, 0] = 1.0  # amplitude 1 rad < range: unclipped; then hinge 1 with A > range below
    genes[1, 0] = 1.3  # outside [0, 1] on purpose: the clip to +-1.047197551 must act
    nb = np.zeros((4, 4), bool)
    for i, js in enumerate(CHAIN_NEIGHBOURS):
        nb[i, list(js)] = True
    params = decode_genes(xp.asarray(genes), xp)
    phase, ref_phase = xp.zeros(4, dtype=xp.float64), [0.0] * 4
    clipped = 0
    for k in range(200):
        touch = TOUCH[(k // 3) % len(TOUCH)]
        target, phase = control_step(phase, xp.asarray(touch, dtype=xp.float64), params, xp.asarray(nb), ControlConfig(), JOINT_RANGE, xp)
        ref_target, ref_phase = spec3_step(ref_phase, touch, genes.tolist(), CHAIN_NEIGHBOURS)
        np.testing.assert_allclose(np.asarray(target), ref_target, atol=1e-10)
        np.testing.assert_allclose(np.asarray(phase), ref_phase, atol=1e-9)
        clipped += abs(ref_target[1]) == JOINT_RANGE
    assert clipped > 0
    if xp_name == "jax":
        jax.config.update("jax_enable_x64", False)


def test_mujoco_rollout_applies_spec3_with_its_own_touch_readings():
    """The wiring of the CPU backend: touch sensors in hinge order, targets on the position
    actuators (ctrl[0::2]), the velocity servos held at 0 (ctrl[1::2]), the phase carried
    over ticks.  The rollout's touch readings (sensordata before each tick) are fed to the
    transcription, which must reproduce every target the rollout applied.  Catches e.g. a
    sensor order that differs from the hinge order, or targets written to the wrong actuators."""
    body = _chain_body()
    rng = np.random.default_rng(3)
    learned = rng.random(15)
    learned[[2, 3, 7, 8, 12, 13]] = [0.1, 0.2, 0.3, 0.1, 0.0, 0.2]  # W, W_N far from 0: touch matters
    genes = hinge_genes(body, learned).tolist()  # layout checked by hand above
    xml = body_to_mjcf(body, BodyConfig(), TerrainConfig("flat"), PHYSICS_PRESETS["fast"])
    seen = []
    rollout(CpuJob(xml, np.array(genes), body.neighbour_matrix()), ControlConfig(duration=4.0), FitnessConfig(), JOINT_RANGE,
            observer=lambda tick, d: seen.append((d.sensordata[:4].copy(), d.ctrl.copy())))
    phase = [0.0] * 4
    touched = set()
    for k in range(len(seen) - 1):
        touch = seen[k][0]  # what the controller read before tick k
        target, phase = spec3_step(phase, touch.tolist(), genes, CHAIN_NEIGHBOURS)
        ctrl = seen[k + 1][1]
        np.testing.assert_allclose(ctrl[0::2], target, atol=1e-12)
        assert not ctrl[1::2].any()
        touched.update(f"{i}:{touch[i] > 0}" for i in range(4))
    # The premise: touch switched on and off for several hinges during the rollout.
    assert sum(f"{i}:True" in touched for i in range(4)) >= 2 and sum(f"{i}:False" in touched for i in range(4)) >= 2
