"""render: a non-blank, moving video and still of a body, from the run database alone."""

import json
import multiprocessing
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjxevo import study

ROOT = Path(__file__).resolve().parents[2]
TINY = Path(__file__).with_name("tiny.toml")

# A warning becomes a failure here: reading the mp4 with imageio-ffmpeg in this (JAX) process
# forked it (preexec_fn) and JAX warned "os.fork() was called ... JAX is multithreaded".
pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning", "error::RuntimeWarning")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "s"
    assert study.main([str(TINY), "--out", str(out), "--quiet"]) == 0
    return out / "hills-b2" / "c2-s0"


def _render(*args, pre=""):
    script = f"import sys\n{pre}\nfrom mjxevo import render\nsys.exit(render.main({[str(a) for a in args]!r}))\n"
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stderr.strip().splitlines()[-1])


def _video_frames(path: str) -> list:
    import imageio.v2 as iio

    return [np.asarray(f) for f in iio.get_reader(path)]


def _read_video(path) -> list:
    """The frames of a video, decoded in a fresh ``spawn`` process: ffmpeg is started with a
    fork, which must not happen in a process that runs JAX."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(_video_frames, (str(path),))


def _read_png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def _check_frames(frames):
    frames = np.asarray(frames, dtype=float)
    assert frames.ndim == 4 and len(frames) > 10
    assert frames[0].var() > 0 and frames[-1].var() > 0  # not blank
    assert np.abs(frames[-1] - frames[0]).mean() > 0.5  # the body moved (camera tracks it over the terrain)


def test_mp4_and_still(run_dir, tmp_path):
    pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    info = _render(run_dir, "--best", "--out", tmp_path / "best.mp4", "--png", tmp_path / "still.png", "--width", "160", "--height", "120")
    assert info["video"] == str(tmp_path / "best.mp4") and info["frames"] == 21  # 1 s at 20 Hz + the first frame
    assert info["replayed_fitness"] == pytest.approx(info["stored_fitness"], abs=0.05)
    frames = _read_video(tmp_path / "best.mp4")
    _check_frames(frames)
    still = _read_png(tmp_path / "still.png")
    assert still.shape == (120, 160, 3) and still.var() > 0


def test_individual_gif_and_fallback_without_imageio(run_dir, tmp_path):
    pytest.importorskip("PIL")
    info = _render(run_dir, "--individual", "0", "--out", tmp_path / "ind.mp4", "--width", "96", "--height", "64",
                   pre="sys.modules['imageio'] = None; sys.modules['imageio.v2'] = None")
    assert info["individual_id"] == 0 and info["video"] == str(tmp_path / "ind.gif")
    from PIL import Image, ImageSequence

    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(tmp_path / "ind.gif"))]
    _check_frames(frames)


def test_bad_individual_exit_2(run_dir):
    p = subprocess.run([sys.executable, "-m", "mjxevo.render", str(run_dir), "--individual", "999999", "--png", "/tmp/x.png"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "no individual 999999" in p.stderr


def _yellow_centroid(frame) -> np.ndarray:
    """Image position (x, y) of the core's yellow (0.9 0.9 0.2): nothing else is yellow."""
    f = np.asarray(frame, dtype=int)
    ys, xs = np.nonzero((f[..., 0] > 150) & (f[..., 1] > 150) & (f[..., 2] < 100))
    assert len(xs) > 20, "the core is not in view"
    return np.array([xs.mean(), ys.mean()])


def test_checker_ground_tracking_camera_and_caption(run_dir, tmp_path):
    """Catches: a uniform ground (no scale), a camera that stays put while the body walks,
    and frames without the time and the distance walked."""
    pytest.importorskip("PIL")
    info = _render(run_dir, "--best", "--out", tmp_path / "v.gif", "--width", "320", "--height", "240")
    from PIL import Image, ImageSequence

    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(tmp_path / "v.gif"))]
    walked = info["replayed_fitness"]
    assert abs(walked) > 0.1  # this body walks: a fixed camera would see it move across the image
    assert info["last_caption"].startswith("t  1.00 s") and f"walked {walked:+.2f} m" in info["last_caption"]
    first, last = frames[0], frames[-1]
    # caption band: dark with white text, on every frame
    for f in (first, last):
        band = f[:10].astype(int)
        assert (band.sum(-1) < 150).mean() > 0.5 and (band.min(-1) > 200).any()
    # the core stays in the middle (tracked) while the checker ground moves past it
    shift = np.abs(_yellow_centroid(last) - _yellow_centroid(first))
    assert shift[0] < 0.06 * 320 and shift[1] < 0.06 * 240, shift
    ground = lambda f: f[170:].astype(int)  # noqa: E731  (the lower part of the image: ground only)
    lum = ground(first).sum(-1)
    assert (lum > lum.mean() + 40).mean() > 0.1 and (lum < lum.mean() - 40).mean() > 0.1  # two kinds of squares
    assert np.abs(ground(last) - ground(first)).mean() > 5  # the pattern moved under the camera


def test_checker_changes_looks_only():
    """Catches: a render whose ground material changes the physics (the replayed fitness
    would no longer be the stored one)."""
    import mujoco

    from mjxevo import config as C
    from mjxevo.body import random_body
    from mjxevo.body.mjcf import body_to_mjcf
    from mjxevo.render import scenic_model

    body = random_body(np.random.default_rng(0), 6, 1)
    for terrain in (C.TerrainConfig("hills"), C.TerrainConfig("flat"), C.TerrainConfig("hills", hill_profile="sine")):
        xml = body_to_mjcf(body, C.BodyConfig(), terrain, C.PHYSICS_PRESETS["fast"], 0.1)
        plain, scenic = mujoco.MjModel.from_xml_string(xml), scenic_model(xml)
        world = [g for g in range(scenic.ngeom) if scenic.geom_bodyid[g] == 0]
        assert world and all(scenic.geom_matid[g] >= 0 for g in world)
        assert all(plain.geom_matid[g] < 0 for g in world)
        for name in ("geom_size", "geom_pos", "geom_friction", "body_mass", "hfield_data", "opt"):
            a, b = getattr(plain, name), getattr(scenic, name)
            if name == "opt":
                assert (a.timestep, a.integrator, a.iterations) == (b.timestep, b.integrator, b.iterations)
            else:
                np.testing.assert_array_equal(a, b)
