"""Check that mjxevo's imports run down its floors, close no circle, and pair no two modules.

    python tools/check_imports.py                     # exit 1 and one line per problem, else a summary
    python tools/check_imports.py --graph             # also print every import edge
    python tools/check_imports.py --function-imports  # also count the imports inside functions, per module

Every module of the package is put on a floor (`FLOORS`, lowest first).  A module may import
modules of its own floor or of lower floors, never of a higher one; no two modules may import
each other; the imports that run may form no circle; and an import inside a function says, in a
comment, which heavy dependency it keeps out (`late_imports_without_a_reason`).  The checks
read every import statement: the ones inside functions (the project imports heavy modules,
JAX, SciPy, orbax, inside the functions that need them so that `--help` stays fast, and such a lazy import is
still a dependency; one that only exists to dodge a circle is a circle), and the ones under
``if TYPE_CHECKING:``.  Those never run, so they close no import-time circle, but they are a
dependency all the same: a type that two modules share belongs in the lower one, so an
annotation import counts for the floors and for the pairs.

`KNOWN_PAIRS` lists the pairs that exist today in files being rewritten elsewhere; they are
reported, not failed, while one direction is an annotation import only, and an entry that no
longer pairs its modules is a problem (remove it).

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
    ("mjxevo", "mjxevo.config", "mjxevo.linalg", "mjxevo.killpoints"),  # the study's parameters (re-exporting their checks); plain arithmetic; where tests kill a run
    ("mjxevo.body",),  # genotypes, their layout in space, MJCF, terrains
    ("mjxevo.control", "mjxevo.learn"),  # controllers of a body; the learners (GP, BO, evosearch)
    # Simulators of bodies with controllers (mjxevo/sim/): each room stands on the ones before it.
    ("mjxevo.sim.interface",),  # the backend contract (Backend, Submitted, results), SimSettings, the backends' names
    ("mjxevo.sim.templates",),  # the template machinery MJX and MuJoCo Warp share
    ("mjxevo.sim.backends.cpu", "mjxevo.sim.backends.sharding", "mjxevo.sim.backends.warp_types"),  # MuJoCo C; MJX's devices; MuJoCo Warp's shared types
    ("mjxevo.sim.backends.mjx_backend", "mjxevo.sim.backends.warp_program"),  # MJX's simulator; MuJoCo Warp's device program
    ("mjxevo.sim.backends.warp_backend",),  # MuJoCo Warp's simulator (host side)
    ("mjxevo.sim.backends.template_backend",),  # the template backends (MJX, MuJoCo Warp), loading their simulators late
    ("mjxevo.sim.backends.hybrid",),  # MuJoCo Warp and MuJoCo C at once
    ("mjxevo.sim.backends",),  # make_backend: a backend by name
    ("mjxevo.sim.calibrate",),  # timing this machine's backends on a run's bodies
    ("mjxevo.sim",),  # the face: re-exports only
    ("mjxevo.lifetime", "mjxevo.evolve"),  # one body's lifetime learning on a simulator; the EA's operators
    ("mjxevo.store",),  # a run's database
    ("mjxevo.analysis",),  # read-only views of stored runs
    ("mjxevo.audit",),  # re-simulating a run's elites (reads stored runs, runs the CPU simulator)
    ("mjxevo.rescore",),  # re-simulating whole populations under reference, beside the audit (uses its pool helpers)
    # A run's rooms (mjxevo/run/): each stands on the ones before it.
    ("mjxevo.run.config",),  # RunConfig, the flags and the --config file
    ("mjxevo.run.state", "mjxevo.run.progress", "mjxevo.run.growths"),  # a run's folder, database meta and checkpoints; progress lines; a template's growth log
    ("mjxevo.run.generation",),  # one generation: plan, evaluate, record, commit
    ("mjxevo.run.backends",),  # the room that decides and builds the simulators (reads stored runs), and their checkpointed state
    ("mjxevo.run.group", "mjxevo.run.resume"),  # the lockstep group; --resume
    ("mjxevo.run",),  # the command line (cli, __main__) and the package that re-exports the rooms
    ("mjxevo.stream_progress", "mjxevo.study_plan"),  # a stream's progress line; a study file -> its groups
    ("mjxevo.stream", "mjxevo.study"),  # many runs in one stream; a study's groups
    ("mjxevo.audit_report", "mjxevo.rescore_report", "mjxevo.report", "mjxevo.render", "mjxevo.export"),  # what people read of finished runs
]

# Pairs of modules that import each other today, each through an annotation import under
# ``if TYPE_CHECKING:``, in files others are rewriting.  Reported, not failed; a new pair fails.
# None left: the sim/ split (issue 30) moved the shared types to the lower modules.
KNOWN_PAIRS: frozenset[frozenset[str]] = frozenset()

# One import: (imported package module, line, inside a function, under ``if TYPE_CHECKING:``).
Edge = tuple[str, int, bool, bool]


def floor_of(module: str, floors: list[tuple[str, ...]] | None = None) -> int:
    floors = FLOORS if floors is None else floors
    root = floors[0][0].partition(".")[0]
    best, floor = -1, None
    for i, prefixes in enumerate(floors):
        for p in prefixes:
            # The package itself ("mjxevo") names only its __init__: a new module must be placed.
            within = module == p or (module.startswith(p + ".") and p != root)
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


def _import_names(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """The dotted names an import statement executes (empty for anything else)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:  # relative: from the importer's package
        package = module if is_package else module.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
    return [f"{base}.{alias.name}" for alias in node.names]  # `from pkg import sub` imports pkg.sub


def _walk(tree: ast.AST):
    """(node, inside a function, under ``if TYPE_CHECKING:``) for every node below ``tree``."""

    def visit(node: ast.AST, in_function: bool, annotations: bool):
        for child in ast.iter_child_nodes(node):
            yield child, in_function, annotations
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            yield from visit(child, nested, annotations or _type_checking_only(child))

    yield from visit(tree, False, False)


def imports_of(path: Path, module: str, is_package: bool, known: set[str]) -> list[Edge]:
    """(imported mjxevo module, line, inside a function, under TYPE_CHECKING) for every import in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    out: list[Edge] = []
    for node, in_function, annotations in _walk(tree):
        for name in _import_names(node, module, is_package):
            target = _resolve(name, known)
            if target and target != module:
                out.append((target, node.lineno, in_function, annotations))
    return out


def function_imports(path: Path) -> int:
    """How many import statements (of any module, the package's or not) sit inside functions."""
    return sum(1 for node, in_function, _ in _walk(ast.parse(path.read_text(), str(path)))
               if in_function and isinstance(node, (ast.Import, ast.ImportFrom)))


def late_imports_without_a_reason(root: Path) -> list[str]:
    """Imports inside functions that say nothing of why they are late.  Such an import is
    only for a heavy dependency kept out of --help, MuJoCo C's worker processes or a
    read-only report (JAX, SciPy, Warp, orbax, the optional extras), and a comment on its
    line, or on the first line of the block of imports it sits in, says so."""
    problems = []
    for path in sorted(root.rglob("*.py")):
        lines = path.read_text().splitlines()
        module = module_name(root, path)
        for node, in_function, _ in _walk(ast.parse("\n".join(lines), str(path))):
            if not (in_function and isinstance(node, (ast.Import, ast.ImportFrom))):
                continue
            i, said = node.lineno - 1, False
            while i >= 0:  # this line, then up through the imports and comments just above it
                text = lines[i].strip()
                if i < node.lineno - 1 and not text.startswith(("import ", "from ", "#")):
                    break
                if "#" in text:
                    said = True
                    break
                i -= 1
            if not said:
                problems.append(f"{module}:{node.lineno} imports inside a function without saying why it is late "
                                f"(move it to the top, or name the heavy dependency it keeps out): {lines[node.lineno - 1].strip()}")
    return problems


def read_graph(root: Path) -> tuple[dict[str, Path], dict[str, list[Edge]]]:
    files = {module_name(root, p): p for p in sorted(root.rglob("*.py"))}
    known = set(files)
    graph = {m: imports_of(p, m, p.name == "__init__.py", known) for m, p in files.items()}
    return files, graph


def _how(in_function: bool, annotations: bool) -> str:
    if annotations:
        return "under TYPE_CHECKING"
    return "inside a function" if in_function else "at module level"


def upward_imports(graph: dict, floors: list[tuple[str, ...]] | None = None, excused: frozenset = frozenset()) -> list[str]:
    """Imports up a floor (``excused``: pairs of modules whose annotation imports are let be)."""
    problems = []
    for module, edges in sorted(graph.items()):
        for target, line, in_function, annotations in edges:
            # A package's __init__ re-exporting its own modules is the package, not a floor above.
            if target.startswith(module + "."):
                continue
            if annotations and frozenset({module, target}) in excused:
                continue
            if floor_of(target, floors) > floor_of(module, floors):
                problems.append(f"{module}:{line} imports {target} {_how(in_function, annotations)}: "
                                f"floor {floor_of(module, floors)} may not import floor {floor_of(target, floors)}")
    return problems


def pairs(graph: dict) -> list[tuple[str, str, bool]]:
    """Every two modules that import each other, TYPE_CHECKING imports included (a package's
    imports of its own modules left out, see `_package_edges_removed`): (a, b, whether both
    directions have an import that runs), a < b."""
    graph = _package_edges_removed(graph)
    runs = {(m, t) for m, edges in graph.items() for t, _, _, annotations in edges if not annotations}
    every = {(m, t) for m, edges in graph.items() for t, _, _, _ in edges}
    return sorted((a, b, (a, b) in runs and (b, a) in runs) for a, b in every if a < b and (b, a) in every)


def _pair_edges(graph: dict, a: str, b: str) -> str:
    return "; ".join(sorted({f"{m}:{line} -> {t}{' (TYPE_CHECKING)' if ann else ''}"
                             for m, o in ((a, b), (b, a)) for t, line, _, ann in graph[m] if t == o}))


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
        for w in {t for t, _, _, _ in graph.get(v, [])}:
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


def _runtime_edges(graph: dict) -> dict:
    """The imports that run (TYPE_CHECKING ones never do, so they close no import-time circle)."""
    return {m: [e for e in edges if not e[3]] for m, edges in graph.items()}


def known_pairs_found(graph: dict, known_pairs: frozenset = KNOWN_PAIRS) -> list[str]:
    """The known pairs still there (reported, not failed)."""
    return [f"known pair {a} <-> {b} ({_pair_edges(graph, a, b)}): to be removed by the sim/ split"
            for a, b, runs in pairs(graph) if frozenset({a, b}) in known_pairs and not runs]


def check(root: Path, floors: list[tuple[str, ...]] | None = None, known_pairs: frozenset = KNOWN_PAIRS) -> list[str]:
    """Every problem of the package at ``root`` (``floors``: default `FLOORS`)."""
    _, graph = read_graph(root)
    found = pairs(graph)
    # A known pair is let be only while one of its directions is an annotation import.
    excused = frozenset(frozenset({a, b}) for a, b, runs in found if frozenset({a, b}) in known_pairs and not runs)
    problems = upward_imports(graph, floors, excused)
    for a, b, _ in found:
        if frozenset({a, b}) not in excused:
            problems.append(f"pair {a} <-> {b} import each other ({_pair_edges(graph, a, b)})")
    for stale in sorted(sorted(p) for p in known_pairs - {frozenset({a, b}) for a, b, _ in found}):
        problems.append(f"known pair {' <-> '.join(stale)} no longer imports each other: remove it from KNOWN_PAIRS")
    # Circles of three or more modules (one of two is a pair, reported above).
    for group in circles(_package_edges_removed(_runtime_edges(graph))):
        if len(group) < 3:
            continue
        members = set(group)
        edges = sorted({f"{m}:{line} -> {t}" for m in group for t, line, _, ann in graph[m] if t in members and not ann})
        problems.append(f"circle between {', '.join(group)} ({'; '.join(edges)})")
    return problems


def main(argv: list[str]) -> int:
    root = Path(__file__).resolve().parent.parent / "mjxevo"
    files, graph = read_graph(root)
    if "--graph" in argv:
        for module, edges in sorted(graph.items()):
            for target, line, in_function, annotations in edges:
                how = " (under TYPE_CHECKING)" if annotations else " (in a function)" if in_function else ""
                print(f"{module}:{line} -> {target}{how}")
    if "--function-imports" in argv:
        counts = {m: function_imports(p) for m, p in files.items()}
        for module, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
            if n:
                print(f"{n:4d}  {module}")
        print(f"{sum(counts.values()):4d}  imports inside functions in {sum(1 for n in counts.values() if n)} of {len(files)} modules")
    for note in known_pairs_found(graph):
        print(note)
    problems = check(root) + late_imports_without_a_reason(root)
    for p in problems:
        print(p)
    if problems:
        return 1
    floors = " < ".join("/".join(p.removeprefix("mjxevo.") for p in prefixes) for prefixes in FLOORS)
    print(f"check_imports: {len(files)} modules, {sum(len(e) for e in graph.values())} imports, no circle, "
          f"no new pair, none runs up a floor, every late import says why ({floors})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
