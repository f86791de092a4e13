"""The package's imports run down its floors and close no circle (tools/check_imports.py).

Catches: a module importing one of a higher floor (e.g. mjxevo.sim importing mjxevo.run,
or mjxevo.run.config importing mjxevo.run.group), at module level or inside a function,
and any import circle (genotype <-> layout was one).
"""

import importlib.util
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _checker():
    spec = importlib.util.spec_from_file_location("check_imports", ROOT / "tools" / "check_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_package_imports_run_down_its_floors_without_a_circle():
    assert _checker().check(ROOT / "mjxevo") == []


def test_the_checker_catches_a_back_import_and_a_circle(tmp_path):
    """The checker itself: a deliberate import up a floor (inside a function, the way the
    project imports heavy modules) and a deliberate circle, in a copy of the package."""
    copy = tmp_path / "mjxevo"
    shutil.copytree(ROOT / "mjxevo", copy, ignore=shutil.ignore_patterns("__pycache__"))
    with open(copy / "sim" / "cpu.py", "a") as f:
        f.write("\n\ndef _back():\n    from mjxevo.run import RunConfig\n\n    return RunConfig\n")
    with open(copy / "body" / "grid.py", "a") as f:
        f.write("\nfrom mjxevo.body.genotype import Body  # noqa: E402\n")
    problems = _checker().check(copy)
    assert any(p.startswith("mjxevo.sim.cpu:") and "imports mjxevo.run inside a function" in p for p in problems), problems
    assert any(p.startswith("circle between mjxevo.body.genotype, mjxevo.body.grid") for p in problems), problems
