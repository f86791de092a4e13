"""Terrains of SPEC section 2: an infinite-looking flat plane, or straight hills.

Hills are ridges across the walking direction (+x), one every ``hill_period`` metres,
the first ``first_ridge`` metres ahead of the spawn (and mirrored behind it, so a robot
walking backwards meets the same terrain).  Triangular ridges are built from two slanted boxes each
on the ground plane (exact, and cheap in MJX: box pairs are culled by distance); other
profiles are a MuJoCo heightfield of two rows (the profile only varies along x).  With the
default 0.1 m grid the triangular ridges' corners land exactly on grid points, so the
piecewise-linear heightfield is exact for them too.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from mjxevo.config import TerrainConfig


def is_flat(cfg: TerrainConfig) -> bool:
    return cfg.name == "flat" or cfg.hill_height == 0


@lru_cache(maxsize=64)
def ridge_centres(cfg: TerrainConfig) -> np.ndarray:
    """Ridge crests along x (read-only: computed once per terrain, it sits in every spawn)."""
    half = cfg.length / 2
    n = int(np.ceil((half - cfg.first_ridge) / cfg.hill_period)) + 1
    ahead = cfg.first_ridge + cfg.hill_period * np.arange(n)
    ahead = ahead[ahead < half]
    out = np.concatenate([-ahead[::-1], ahead])
    out.flags.writeable = False
    return out


def height_at(cfg: TerrainConfig, x: np.ndarray) -> np.ndarray:
    """Terrain height (m) at positions x along the walking direction."""
    x = np.asarray(x, dtype=float)
    if is_flat(cfg):
        return np.zeros_like(x)
    d = np.min(np.abs(x[..., None] - ridge_centres(cfg)), axis=-1)
    u = np.clip(1.0 - d / (cfg.hill_base / 2), 0.0, 1.0)
    if cfg.hill_profile == "sine":
        u = 0.5 - 0.5 * np.cos(np.pi * u)
    return cfg.hill_height * u


@lru_cache(maxsize=64)
def heightfield_columns(cfg: TerrainConfig) -> np.ndarray:
    """Grid columns along x (read-only, computed once per terrain)."""
    n = int(round(cfg.length / cfg.grid_step)) + 1
    out = np.linspace(-cfg.length / 2, cfg.length / 2, n)
    out.flags.writeable = False
    return out


def max_height_between(cfg: TerrainConfig, x0: float, x1: float) -> float:
    return float(max_heights_between(cfg, np.array([x0]), np.array([x1]))[0])


def max_heights_between(cfg: TerrainConfig, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """[n] highest terrain point over each [x0, x1]: the profile is piecewise linear between
    grid columns, so its maximum is at an end or at a column inside."""
    x0, x1 = np.asarray(x0, float), np.asarray(x1, float)
    if is_flat(cfg):
        return np.zeros(len(x0))
    columns = heightfield_columns(cfg)
    inside = (columns >= x0[:, None]) & (columns <= x1[:, None])
    at_columns = np.where(inside, _column_heights(cfg), -np.inf).max(axis=1, initial=-np.inf)
    return np.maximum(np.maximum(height_at(cfg, x0), height_at(cfg, x1)), at_columns)


@lru_cache(maxsize=64)
def _column_heights(cfg: TerrainConfig) -> np.ndarray:
    out = height_at(cfg, heightfield_columns(cfg))
    out.flags.writeable = False
    return out


RIDGE_BOX_THICKNESS = 0.4  # m: deep enough that every slope box's underside stays underground
# A flat world that shares an MJX template with hills carries the hills' ridge boxes
# *parked*: transparent (the mark MJX's leaf getters switch off, as for parked robot geoms)
# and this far below the ground, where no robot ever comes (fall_z is -1 m, and a body
# that low scores 0 anyway), so their pairs are culled last and never touch.
PARKED_RIDGE_DEPTH = 100.0


def _plane(cfg: TerrainConfig, contact: str) -> str:
    return f'<geom name="terrain" type="plane" size="{cfg.length / 2} {cfg.width / 2} 0.1" {contact} rgba="0.6 0.7 0.6 1"/>'


def _ridge_boxes(cfg: TerrainConfig, contact: str, parked: bool = False) -> list[str]:
    """Two boxes per triangular ridge whose top faces are its two slopes.

    A slope box's top face runs exactly from the ridge foot to its crest; the box extends
    below it (perpendicular to the slope), so its foot end lies underground and, for slopes
    of at most 45 degrees, its crest end lies inside the other slope's box: the union's
    surface is the triangle profile, nothing else.
    """
    half_base, h, t = cfg.hill_base / 2, cfg.hill_height, RIDGE_BOX_THICKNESS
    depth, rgba = (PARKED_RIDGE_DEPTH, "0 0 0 0") if parked else (0.0, "0.6 0.7 0.6 1")
    slope = float(np.hypot(half_base, h))
    angle = float(np.arctan2(h, half_base))
    out = []
    for k, c in enumerate(ridge_centres(cfg)):
        for side, sign in (("up", -1.0), ("down", 1.0)):
            # Centre: the slope's midpoint moved t/2 into the ridge along the slope's inward normal.
            mid = np.array([c + sign * half_base / 2, h / 2])
            inward = np.array([-sign * np.sin(angle), -np.cos(angle)])
            centre = mid + inward * t / 2 - np.array([0.0, depth])
            # Rotation about +y by -sign*angle tilts the box's top face onto the slope.
            a = -sign * angle
            quat = f"{np.cos(-a / 2):.12g} 0 {np.sin(-a / 2):.12g} 0"
            out.append(
                f'<geom name="ridge{k}_{side}" type="box" size="{slope / 2:.12g} {cfg.width / 2} {t / 2}" '
                f'pos="{centre[0]:.12g} 0 {centre[1]:.12g}" quat="{quat}" {contact} rgba="{rgba}"/>'
            )
    return out


def has_ridges(cfg: TerrainConfig) -> bool:
    """Whether the terrain is hills built from ridge boxes."""
    return not is_flat(cfg) and cfg.ridge_boxes


def terrain_xml(cfg: TerrainConfig, parked_ridges: TerrainConfig | None = None) -> tuple[str, str]:
    """(asset xml, worldbody xml) of the terrain. Terrain geoms collide with robots only.

    ``parked_ridges`` (box-built hills): a flat terrain also carries these hills' ridge
    boxes, parked, so that flat and hilly worlds have one MJX structure.
    """
    contact = 'contype="0" conaffinity="1"'
    if is_flat(cfg):
        if parked_ridges is None:
            return "", _plane(cfg, contact)
        if not has_ridges(parked_ridges):
            raise ValueError("parked_ridges: expected box-built hills")
        return "", "\n    ".join([_plane(cfg, contact)] + _ridge_boxes(parked_ridges, contact, parked=True))
    if cfg.ridge_boxes:
        return "", "\n    ".join([_plane(cfg, contact)] + _ridge_boxes(cfg, contact))
    xs = heightfield_columns(cfg)
    row = height_at(cfg, xs) / cfg.hill_height
    data = " ".join(f"{v:.9g}" for v in np.concatenate([row, row]))
    asset = (
        f'<hfield name="hills" nrow="2" ncol="{len(xs)}" '
        f'size="{cfg.length / 2} {cfg.width / 2} {cfg.hill_height} 0.1" elevation="{data}"/>'
    )
    world = f'<geom name="terrain" type="hfield" hfield="hills" {contact} rgba="0.6 0.7 0.6 1"/>'
    return asset, world
