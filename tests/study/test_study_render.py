"""render: a non-blank, moving video and still of a body, from the run database alone."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjxevo import study

ROOT = Path(__file__).resolve().parents[2]
TINY = Path(__file__).with_name("tiny.toml")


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


def _read_png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def _check_frames(frames):
    frames = np.asarray(frames, dtype=float)
    assert frames.ndim == 4 and len(frames) > 10
    assert frames[0].var() > 0 and frames[-1].var() > 0  # not blank
    assert np.abs(frames[-1] - frames[0]).mean() > 0.5  # the body moved (camera tracks it over the terrain)


def test_mp4_and_still(run_dir, tmp_path):
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    info = _render(run_dir, "--best", "--out", tmp_path / "best.mp4", "--png", tmp_path / "still.png", "--width", "160", "--height", "120")
    assert info["video"] == str(tmp_path / "best.mp4") and info["frames"] == 21  # 1 s at 20 Hz + the first frame
    assert info["replayed_fitness"] == pytest.approx(info["stored_fitness"], abs=0.05)
    frames = [f for f in iio.get_reader(tmp_path / "best.mp4")]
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
