"""Check that mjxevo's imports run down its floors and close no circle.

    python tools/check_imports.py            # exit 1 and one line per problem, else a summary
    python tools/check_imports.py --graph    # also print every import edge

Every module of the package is put on a floor (`FLOORS`, lowest first).  A module may import
modules of its own floor or of lower floors, never of a higher one, and the imports between
modules may form no circle.  Both checks read every import statement, the ones inside
functions included: the project imports heavy modules (JAX, MuJoCo, orbax) inside the
functions that need them so that `--help` stays fast, and such a lazy import is still a
dependency.  An import inside a function that only exists to dodge a circle is a circle.
Only imports under ``if TYPE_CHECKING:`` are left out: they never run (annotations).

The file is read, never imported, so the check needs nothing installed but Python.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

# Floors, lowest first: a module's floor is the first entry whose prefix names it (the longest
# prefix wins).  What each floor needs from the ones below it says why it is where it is.
ROOT = "mjxevo"
FLOORS: list[tuple[str, ...]] = [
    ("mjxevo.config_checks",),  # how a user-given config value is checked (names the config classes only by name)
    ("mjxevo", "mjxevo.config", "mjxevo.linalg"),  # the study's parameters (re-exporting their checks); plain arithmetic
    ("mjxevo.body",),  # genotypes, their layout in space, MJCF, terrains
    ("mjxevo.control", "mjxevo.learn"),  # controllers of a body; the learners (GP, BO, evosearch)
    ("mjxevo.sim",),  # simulators of bodies with controllers
    ("mjxevo.lifetime", "mjxevo.evolve"),  # one body's lifetime learning on a simulator; the EA's operators
    ("mjxevo.store",),  # a run's database
    ("mjxevo.analysis",),  # read-only views of stored runs
    ("mjxevo.audit",),  # re-simulating a run's elites (reads stored runs, runs the CPU simulator)
    # A run's rooms (mjxevo/run/): each stands on the ones before it.
    ("mjxevo.run.config",),  # RunConfig, the flags and the --config file
    ("mjxevo.run.state", "mjxevo.run.progress"),  # a run's folder, database meta and checkpoints; progress lines
    ("mjxevo.run.generation",),  # one generation: plan, evaluate, record, commit
    ("mjxevo.run.backends",),  # which simulator a run uses (reads stored runs), and its checkpointed state
    ("mjxevo.run.group", "mjxevo.run.resume"),  # the lockstep group; --resume
    ("mjxevo.run",),  # the command line (cli, __main__) and the package that re-exports the rooms
    ("mjxevo.stream_progress", "mjxevo.study_plan"),  # a stream's progress line; a study file -> its groups
    ("mjxevo.stream", "mjxevo.study"),  # many runs in one stream; a study's groups
    ("mjxevo.audit_report", "mjxevo.report", "mjxevo.render", "mjxevo.export"),  # what people read of finished runs
]


def floor_of(module: str) -> int:
    best, floor = -1, None
    for i, prefixes in enumerate(FLOORS):
        for p in prefixes:
            # The package itself ("mjxevo") names only its __init__: a new module must be placed.
            within = module == p or (module.startswith(p + ".") and p != ROOT)
            if within and len(p) > best:
                best, floor = len(p), i
    if floor is None:
        raise SystemExit(f"check_imports: {module} is on no floor; add it to FLOORS")
    return floor


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(name: str, known: set[str]) -> str | None:
    """The most specific package module that ``name`` (a dotted import) executes."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def _type_checking_only(node: ast.AST) -> bool:
    """``if TYPE_CHECKING:``: imports for annotations, which never run (``from __future__
    import annotations`` keeps them text); the names they bring are read by type checkers."""
    if not isinstance(node, ast.If) or node.orelse:
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path, module: str, is_package: bool, known: set[str]) -> list[tuple[str, int, bool]]:
    """(imported mjxevo module, line, inside a function) for every import in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if _type_checking_only(child):
                continue
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for alias in child.names:
                    target = _resolve(alias.name, known)
                    if target:
                        out.append((target, child.lineno, in_function))
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative: from the importer's package
                    package = module if is_package else module.rpartition(".")[0]
                    for _ in range(child.level - 1):
                        package = package.rpartition(".")[0]
                    base = f"{package}.{base}" if base else package
                for alias in child.names:  # `from pkg import sub` imports the submodule pkg.sub
                    target = _resolve(f"{base}.{alias.name}", known)
                    if target:
                        out.append((target, child.lineno, in_function))
            visit(child, nested)

    visit(tree, False)
    return [(t, line, f) for t, line, f in out if t != module]


def read_graph(root: Path) -> tuple[dict[str, Path], dict[str, list[tuple[str, int, bool]]]]:
    files = {module_name(root, p): p for p in sorted(root.rglob("*.py"))}
    known = set(files)
    graph = {m: imports_of(p, m, p.name == "__init__.py", known) for m, p in files.items()}
    return files, graph


def upward_imports(graph: dict) -> list[str]:
    problems = []
    for module, edges in sorted(graph.items()):
        for target, line, in_function in edges:
            # A package's __init__ re-exporting its own modules is the package, not a floor above.
            if target.startswith(module + "."):
                continue
            if floor_of(target) > floor_of(module):
                where = "inside a function" if in_function else "at module level"
                problems.append(f"{module}:{line} imports {target} {where}: floor {floor_of(module)} may not import floor {floor_of(target)}")
    return problems


def circles(graph: dict) -> list[list[str]]:
    """Every strongly connected group of two or more modules (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in {t for t, _, _ in graph.get(v, [])}:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(found)


def _package_edges_removed(graph: dict) -> dict:
    """The graph without a package's imports of its own modules: ``mjxevo/run/__init__.py``
    re-exporting ``mjxevo.run.group`` is not a dependency of the package's modules on it
    (Python runs a module's package first, and the package then imports the module)."""
    return {m: [e for e in edges if not e[0].startswith(m + ".")] for m, edges in graph.items()}


def check(root: Path) -> list[str]:
    _, graph = read_graph(root)
    problems = upward_imports(graph)
    for group in circles(_package_edges_removed(graph)):
        members = set(group)
        edges = sorted({f"{m}:{line} -> {t}" for m in group for t, line, _ in graph[m] if t in members})
        problems.append(f"circle between {', '.join(group)} ({'; '.join(edges)})")
    return problems


def main(argv: list[str]) -> int:
    root = Path(__file__).resolve().parent.parent / "mjxevo"
    files, graph = read_graph(root)
    if "--graph" in argv:
        for module, edges in sorted(graph.items()):
            for target, line, in_function in edges:
                print(f"{module}:{line} -> {target}{' (in a function)' if in_function else ''}")
    problems = check(root)
    for p in problems:
        print(p)
    if problems:
        return 1
    floors = " < ".join("/".join(p.removeprefix("mjxevo.") for p in prefixes) for prefixes in FLOORS)
    print(f"check_imports: {len(files)} modules, {sum(len(e) for e in graph.values())} imports, no circle, none runs up a floor ({floors})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
