"""The package's imports run down its floors, close no circle and pair no two modules
(tools/check_imports.py).

Catches: a module importing one of a higher floor (e.g. mjxevo.sim importing mjxevo.run,
or mjxevo.run.config importing mjxevo.run.group), at module level, inside a function or under
``if TYPE_CHECKING:``; two modules importing each other, annotation imports included
(genotype <-> layout was one); any import circle; and a `KNOWN_PAIRS` entry left behind after
its pair is gone.  The checker itself is tested on small purpose-made packages: each kind of
problem is reported there (checked: with the TYPE_CHECKING imports skipped again, or the
pair check off, or the floor check off, these tests fail).
"""

import importlib.util
import shutil
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _checker():
    spec = importlib.util.spec_from_file_location("check_imports", ROOT / "tools" / "check_imports.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# A fake package's floors, lowest first (the package itself and its `low` modules at the bottom).
FLOORS = [("fake", "fake.low", "fake.a", "fake.b", "fake.c", "fake.sub"), ("fake.high",)]


def _package(tmp_path: Path, files: dict[str, str]) -> Path:
    """A package `fake` under tmp_path: {relative path: source}; every folder gets an __init__."""
    root = tmp_path / "fake"
    for rel, text in {"__init__.py": "", **files}.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        for folder in path.relative_to(root).parents:
            (root / folder / "__init__.py").touch()
        path.write_text(textwrap.dedent(text))
    return root


def _check(root: Path, known_pairs=frozenset()):
    return _checker().check(root, FLOORS, frozenset(frozenset(p) for p in known_pairs))


def test_the_package_imports_run_down_its_floors_without_a_circle_or_a_new_pair():
    checker = _checker()
    assert checker.check(ROOT / "mjxevo") == []


def test_every_late_import_of_the_package_says_why():
    assert _checker().late_imports_without_a_reason(ROOT / "mjxevo") == []


def test_the_checker_catches_a_late_import_that_says_nothing(tmp_path):
    """An import inside a function passes with a comment on its line or on the first line of
    its block of imports, and fails without one (catches a late import added to dodge a
    circle or by habit, which issue 30 asked to move up)."""
    root = _package(tmp_path, {
        "a.py": "def f():\n    import json\n    return json\n",
        "b.py": "def f():\n    import jax  # heavy: loaded late on purpose\n    return jax\n",
        "c.py": "def f():\n    # SciPy: loaded late on purpose\n    import scipy\n    import scipy.stats\n\n    return scipy\n",
        "d.py": "def f():\n    x = 1  # a comment on code\n    import re\n    return re, x\n",
    })
    problems = _checker().late_imports_without_a_reason(root)
    assert [p.split(" ")[0] for p in problems] == ["fake.a:2", "fake.d:3"], problems


def test_the_known_pairs_are_reported():
    """The pairs `KNOWN_PAIRS` lets be are still printed (to be removed by the sim/ split)."""
    checker = _checker()
    _, graph = checker.read_graph(ROOT / "mjxevo")
    notes = checker.known_pairs_found(graph)
    assert len(notes) == len(checker.KNOWN_PAIRS), notes
    assert all(n.startswith("known pair ") and "(TYPE_CHECKING)" in n for n in notes), notes


def test_a_clean_package_passes(tmp_path):
    """No false alarm: imports down a floor, within a floor one way, a package re-exporting its
    own module (which imports the package back), and annotation imports down a floor."""
    root = _package(tmp_path, {
        "low.py": "X = 1\n",
        "a.py": "from fake.low import X\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fake.a import X\n",
        "sub/__init__.py": "from fake.sub.m import Y\n",
        "sub/m.py": "import fake.sub\nY = 2\n",
        "high.py": "def f():\n    from fake import a\n    return a\n",
    })
    assert _check(root) == []


def test_the_checker_catches_imports_up_a_floor(tmp_path):
    """At module level, inside a function and under TYPE_CHECKING."""
    root = _package(tmp_path, {
        "high.py": "X = 1\n",
        "a.py": "from fake.high import X\n",
        "b.py": "def f():\n    import fake.high\n    return fake.high\n",
        "c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fake.high import X\n",
    })
    problems = _check(root)
    for module, how in [("fake.a:1", "at module level"), ("fake.b:2", "inside a function"), ("fake.c:3", "under TYPE_CHECKING")]:
        assert any(p.startswith(module) and f"imports fake.high {how}: floor 0 may not import floor 1" in p for p in problems), problems
    assert len(problems) == 3, problems


def test_the_checker_catches_two_modules_that_import_each_other(tmp_path):
    """Through an annotation import (never run, so no import-time circle) and through a lazy
    import inside a function."""
    root = _package(tmp_path, {
        "a.py": "from fake.b import Y\nX = 1\n",
        "b.py": "from __future__ import annotations\nimport typing\nif typing.TYPE_CHECKING:\n    from fake.a import X\nY = 2\n",
        "c.py": "import fake.low\n",
        "low.py": "def f():\n    from fake import c\n    return c\n",
    })
    problems = _check(root)
    assert "pair fake.a <-> fake.b import each other (fake.a:1 -> fake.b; fake.b:4 -> fake.a (TYPE_CHECKING))" in problems, problems
    assert "pair fake.c <-> fake.low import each other (fake.c:1 -> fake.low; fake.low:2 -> fake.c)" in problems, problems
    assert len(problems) == 2, problems


def test_a_known_pair_is_let_be_only_while_one_way_is_an_annotation(tmp_path):
    """`KNOWN_PAIRS`: a listed annotation pair passes (and is reported); the same pair importing
    each other at run time fails; an entry whose pair is gone fails (remove it)."""
    files = {"a.py": "from fake.b import Y\nX = 1\n",
             "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from fake.a import X\nY = 2\n"}
    root = _package(tmp_path / "one", files)
    assert _check(root, [{"fake.a", "fake.b"}]) == []
    _, graph = _checker().read_graph(root)
    assert _checker().known_pairs_found(graph, frozenset({frozenset({"fake.a", "fake.b"})})) != []
    assert _check(root, [{"fake.a", "fake.b"}, {"fake.a", "fake.c"}]) == [
        "known pair fake.a <-> fake.c no longer imports each other: remove it from KNOWN_PAIRS"]

    runs = _package(tmp_path / "two", {**files, "b.py": "def f():\n    from fake.a import X\n    return X\nY = 2\n"})
    assert any(p.startswith("pair fake.a <-> fake.b import each other") for p in _check(runs, [{"fake.a", "fake.b"}]))


def test_the_checker_catches_a_circle_of_three(tmp_path):
    root = _package(tmp_path, {"a.py": "import fake.b\n", "b.py": "import fake.c\n", "c.py": "def f():\n    import fake.a\n"})
    assert _check(root) == ["circle between fake.a, fake.b, fake.c (fake.a:1 -> fake.b; fake.b:1 -> fake.c; fake.c:2 -> fake.a)"]


def test_the_checker_catches_a_back_import_and_a_pair_in_the_real_package(tmp_path):
    """A deliberate import up a floor (inside a function, the way the project imports heavy
    modules) and a deliberate pair, in a copy of the package with its own floors."""
    copy = tmp_path / "mjxevo"
    shutil.copytree(ROOT / "mjxevo", copy, ignore=shutil.ignore_patterns("__pycache__"))
    with open(copy / "sim" / "backends" / "cpu.py", "a") as f:
        f.write("\n\ndef _back():\n    from mjxevo.run import RunConfig\n\n    return RunConfig\n")
    with open(copy / "evolve" / "operators.py", "a") as f:
        f.write("\nfrom typing import TYPE_CHECKING  # noqa: E402\n\nif TYPE_CHECKING:\n    from mjxevo.lifetime import BodyOutcome\n")
    with open(copy / "lifetime.py", "a") as f:
        f.write("\n\ndef _pair():\n    from mjxevo.evolve import operators\n\n    return operators\n")
    problems = _checker().check(copy)
    assert any(p.startswith("mjxevo.sim.backends.cpu:") and "imports mjxevo.run inside a function" in p for p in problems), problems
    assert any(p.startswith("pair mjxevo.evolve.operators <-> mjxevo.lifetime import each other") for p in problems), problems
    assert len(problems) == 2, problems


def test_function_imports_are_counted(tmp_path):
    root = _package(tmp_path, {"a.py": "import os\n\ndef f():\n    import json\n    from fake import low\n\n    def g():\n        import re\n",
                               "low.py": "lam = lambda: __import__('os')\n"})
    checker = _checker()
    assert checker.function_imports(root / "a.py") == 3 and checker.function_imports(root / "low.py") == 0
