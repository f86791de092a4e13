"""The grid a body's modules sit on: module kinds, their faces and the face rotations.

Owns the arrangement of modules in space that both the genotype (`genotype.Body.placed`)
and the physical layout (`layout`) read: which faces each kind of module offers, where a
face points in the module's frame, and the exact integer rotation a child attached there
gets.  It imports nothing of the package, so genotype and layout both stand on it.
"""

from __future__ import annotations

import numpy as np

CORE, BRICK, HINGE = "core", "brick", "hinge"
MODULE_TYPES = (CORE, BRICK, HINGE)

# Face directions in the module's local frame.
FACE_DIRECTIONS: dict[str, np.ndarray] = {
    "front": np.array([1, 0, 0]),
    "back": np.array([-1, 0, 0]),
    "left": np.array([0, 1, 0]),
    "right": np.array([0, -1, 0]),
    "up": np.array([0, 0, 1]),
    "down": np.array([0, 0, -1]),
}
CHILD_FACES: dict[str, tuple[str, ...]] = {
    CORE: ("front", "right", "back", "left", "up", "down"),
    BRICK: ("front", "left", "right", "up", "down"),
    HINGE: ("front",),
}
CORE_FACES = CHILD_FACES[CORE]


def _rz(quarter_turns: int) -> np.ndarray:
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _ry(quarter_turns: int) -> np.ndarray:
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rx(quarter_turns: int) -> np.ndarray:
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


# Rotation that takes a module's +x onto the face direction (exact integer matrices).
FACE_ROTATION: dict[str, np.ndarray] = {
    "front": _rz(0),
    "back": _rz(2),
    "left": _rz(1),
    "right": _rz(3),
    "up": _ry(3),
    "down": _ry(1),
}
for _face, _rot in FACE_ROTATION.items():
    assert (_rot @ np.array([1, 0, 0]) == FACE_DIRECTIONS[_face]).all()


# ---- the 24 grid rotations as indices ---------------------------------------------------
# A body's placement multiplies small integer matrices once per module (`Body.placed`), on
# every validation and free-slot search of the EA and every look-ahead of a template growth;
# with the rotations numbered, a child's rotation and a face's step are table look-ups.
def _rotation_group() -> list[np.ndarray]:
    found: dict[bytes, np.ndarray] = {}
    frontier = [np.eye(3, dtype=int)]
    generators = [rx(1), _ry(1), _rz(1)]
    while frontier:
        r = frontier.pop()
        if r.tobytes() in found:
            continue
        found[r.tobytes()] = r
        frontier.extend(r @ g for g in generators)
    return list(found.values())


ROTATIONS: tuple[np.ndarray, ...] = tuple(_rotation_group())
for _r in ROTATIONS:
    _r.setflags(write=False)  # shared by every placed module: never edited in place
_ROTATION_INDEX = {r.tobytes(): i for i, r in enumerate(ROTATIONS)}
IDENTITY_ROTATION = _ROTATION_INDEX[np.eye(3, dtype=int).tobytes()]
# (rotation, face, child's quarter turns) -> the child's rotation: rot @ FACE_ROTATION[face] @ rx(turns)
CHILD_ROTATION: dict[tuple[int, str, int], int] = {
    (i, face, turns): _ROTATION_INDEX[(r @ FACE_ROTATION[face] @ rx(turns)).tobytes()]
    for i, r in enumerate(ROTATIONS) for face in FACE_ROTATION for turns in range(4)
}
# (rotation, face) -> the grid step to the cell beyond that face: rot @ FACE_DIRECTIONS[face]
FACE_STEP: dict[tuple[int, str], tuple[int, int, int]] = {
    (i, face): tuple(int(c) for c in r @ d) for i, r in enumerate(ROTATIONS) for face, d in FACE_DIRECTIONS.items()
}
assert len(ROTATIONS) == 24
