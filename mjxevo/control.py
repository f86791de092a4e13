"""The controller of SPEC 3: one phase oscillator per hinge with touch feedback.

Written once against an array namespace ``xp`` (``numpy`` or ``jax.numpy``) so that
the MuJoCo C backend and the MJX backend run literally the same arithmetic.

Per control step (20 Hz, dt = 0.05 s), for every hinge with genes g = (g0..g4):
    A = g0, P = 2 pi g1, W = 4 g2 - 4, W_N = 4 g3 - 4, O = 2 pi g4, F = 4
    theta = A sin(phi + F P)                                   (joint target)
    phi  += dt F + dt s W sin(phi + O) + dt s_N W_N sin(phi + O)
where s = 1 when the hinge's touch sensor reads > 0 and s_N = 1 when any neighbouring
hinge (grid Manhattan distance <= 2) touches.  phi starts at 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.config import ControlConfig


@dataclass(frozen=True)
class OscillatorParams:
    amplitude: object
    phase_shift: object  # P
    touch_weight: object  # W
    neighbour_weight: object  # W_N
    touch_offset: object  # O


def decode_genes(genes, xp=np) -> OscillatorParams:
    """[..., 5] genes in [0, 1] -> oscillator parameters."""
    two_pi = 2 * np.pi
    return OscillatorParams(
        amplitude=genes[..., 0],
        phase_shift=two_pi * genes[..., 1],
        touch_weight=4 * genes[..., 2] - 4,
        neighbour_weight=4 * genes[..., 3] - 4,
        touch_offset=two_pi * genes[..., 4],
    )


def control_step(phase, touch, params: OscillatorParams, neighbours, cfg: ControlConfig, joint_range: float, xp=np):
    """One 20 Hz step. Returns (joint targets, next phase).

    phase, touch: [h]; neighbours: [h, h] bool (padding hinges have no neighbours);
    params: decoded per-hinge parameters ([h] each).
    """
    s = (touch > 0).astype(phase.dtype)
    s_neighbour = xp.any(neighbours & (touch > 0)[None, :], axis=1).astype(phase.dtype)
    dt, f = cfg.control_dt, cfg.frequency_scale
    target = params.amplitude * xp.sin(phase + f * params.phase_shift)
    feedback = xp.sin(phase + params.touch_offset)
    next_phase = phase + dt * f + dt * s * params.touch_weight * feedback + dt * s_neighbour * params.neighbour_weight * feedback
    return xp.clip(target, -joint_range, joint_range), next_phase


def hinge_genes(body: Body, learned: np.ndarray, genes_per_set: int = 5) -> np.ndarray:
    """Per-hinge genes [h, 5] from a learner's flat vector over the body's used sets.

    The learner searches [0, 1]^(5k) with k = number of distinct sets the body uses;
    slot j of that vector belongs to the j-th used set in sorted order.
    """
    learned = np.asarray(learned, dtype=float)
    sets = learned[: genes_per_set * max(1, len(body.used_controller_sets()))].reshape(-1, genes_per_set)
    return sets[body.hinge_set_slots()] if body.n_hinges else np.zeros((0, genes_per_set))
