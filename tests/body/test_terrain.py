"""Terrains: both hill geometries reproduce SPEC 2's profile; bad settings are refused."""

import mujoco
import numpy as np
import pytest

from mjxevo.body.terrain import height_at, terrain_xml
from mjxevo.config import TerrainConfig


def _surface(cfg: TerrainConfig, xs, ys):
    asset, world = terrain_xml(cfg)
    m = mujoco.MjModel.from_xml_string(f"<mujoco><asset>{asset}</asset><worldbody>{world}</worldbody></mujoco>")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    hit = np.zeros(1, np.int32)
    top = 5.0
    return m, np.array([[top - mujoco.mj_ray(m, d, np.array([x, y, top]), np.array([0.0, 0, -1]), None, 1, -1, hit) for x in xs] for y in ys])


@pytest.mark.parametrize("geometry", ["hfield", "boxes"])
@pytest.mark.parametrize("height", [0.35, 0.1225])
def test_hill_surface_is_the_profile(geometry, height):
    cfg = TerrainConfig("hills", hill_height=height, hill_geometry=geometry)
    xs = np.sort(np.append(np.linspace(-cfg.length / 2 + 0.3, cfg.length / 2 - 0.3, 2001), [cfg.first_ridge, -cfg.first_ridge]))
    m, z = _surface(cfg, xs, ys=(-7.0, 0.0, 3.3))
    assert np.abs(z - height_at(cfg, xs)[None]).max() < 1e-8
    # The first ridge's crest is first_ridge ahead of the spawn (and behind it).
    crest = z[:, np.searchsorted(xs, cfg.first_ridge)]
    assert z.max() == pytest.approx(height) and crest == pytest.approx(height)
    assert (m.geom_type == mujoco.mjtGeom.mjGEOM_BOX).sum() == (0 if geometry == "hfield" else 2 * 20)


def test_auto_geometry_uses_boxes_only_where_they_are_exact():
    assert TerrainConfig("hills").ridge_boxes
    assert not TerrainConfig("hills", hill_profile="sine").ridge_boxes
    assert not TerrainConfig("hills", hill_height=0.6).ridge_boxes  # slopes steeper than 45 degrees
    with pytest.raises(ValueError, match="hill_geometry"):
        TerrainConfig("hills", hill_geometry="mesh")
    with pytest.raises(ValueError, match="triangle"):
        TerrainConfig("hills", hill_geometry="boxes", hill_profile="sine")
    with pytest.raises(ValueError, match="45 degrees"):
        TerrainConfig("hills", hill_geometry="boxes", hill_height=0.6)
