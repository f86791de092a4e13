"""A dependency that is not installed (issue 36): each command that needs one says, in one
line, what to install and exits 2; none ends in a traceback.  Each case hides the module
(``sys.modules[name] = None``: its import raises ImportError, as when it is not installed)
in a fresh interpreter and runs the command's ``main``."""

import subprocess
import sys
from pathlib import Path

import pytest

from mjxevo import run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    """One finished tiny run (3 bodies, 0.2-s evaluations, no audit): what report, export and render read."""
    out = tmp_path_factory.mktemp("extras") / "s"
    assert run.main(["--budget", "1", "--generations", "0", "--population", "3", "--offspring", "2", "--duration", "0.2",
                     "--backend", "mujoco", "--workers", "1", "--audit", "off", "--quiet", "--out", str(out)]) == 0
    return out


def _main_without(hidden: list[str], module: str, argv: list[str]) -> subprocess.CompletedProcess:
    script = ("import sys\n" + "".join(f"sys.modules[{h!r}] = None\n" for h in hidden)
              + f"from mjxevo import {module}\nsys.exit({module}.main({argv!r}))\n")
    return subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("hidden, module, argv, names", [
    (["matplotlib"], "report", ["{study}", "--out", "{tmp}/report"], "pip install -e . installs it"),
    (["pyarrow", "pyarrow.parquet"], "export", ["{study}", "--out", "{tmp}/s.parquet", "--parquet"], "pip install 'mjxevo[parquet]'"),
    (["ray"], "study", [str(ROOT / "tests" / "study" / "tiny.toml"), "--out", "{tmp}/study", "--ray-address", "auto"], "pip install 'mjxevo[ray]'"),
], ids=["report-matplotlib", "export-parquet", "study-ray"])
def test_a_missing_dependency_is_one_line_and_exit_2(study_dir, tmp_path, hidden, module, argv, names):
    """Catches: a traceback (the report's matplotlib import failing inside the figures, after
    its audits ran); an error that does not name what to install; a command that wrote its
    output folder before it found the dependency missing."""
    argv = [a.format(study=study_dir, tmp=tmp_path) for a in argv]
    p = _main_without(hidden, module, argv)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr[-3000:]
    assert len(err) == 1 and err[0].startswith("error: ") and names in err[0], err
    assert "Traceback" not in p.stderr
    assert not any(tmp_path.iterdir()), list(tmp_path.iterdir())


def test_render_without_its_extra_still_draws_and_names_it(study_dir, tmp_path):
    """`python -m mjxevo.render RUN --best --out best.mp4`, the command a run prints, on an
    install without mjxevo[render] (no imageio, no Pillow): PNG frames instead of the video,
    one warning naming the extra, exit 0.

    Catches: a traceback from the video writer's import; a warning that does not say what to
    install; nothing written."""
    p = _main_without(["imageio", "imageio.v2", "imageio_ffmpeg", "PIL", "PIL.Image"], "render",
                      [str(study_dir / "c1-s0"), "--best", "--out", str(tmp_path / "best.mp4"), "--duration", "0.2", "--width", "64",
                       "--height", "48"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    warnings = [line for line in p.stderr.splitlines() if line.startswith("warning:")]
    assert warnings and all("mjxevo[render]" in w or "Pillow" in w for w in warnings), warnings
    assert len(list((tmp_path / "best_frames").glob("frame_*.png"))) > 1
