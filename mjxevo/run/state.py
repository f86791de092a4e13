"""A run's state on disk and in memory: its folder, its database's stored config, its
checkpoints, and the checks that decide whether a folder may be started or resumed.

`RunState` opens (or creates) a run's database, refuses a folder that holds another run,
and on --resume restores the population of the last generation the database holds (the
database is a run's whole state; orbax checkpoints, which runs wrote before the growth log
of `mjxevo.run.growths`, are read only for the template of such an older run).  The folder helpers give one-line `UsageError`s for the other commands
too (mjxevo.study, mjxevo.report, mjxevo.render).
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxevo import config as C
from mjxevo.body.genotype import Body
from mjxevo.run.config import RunConfig, UsageError
from mjxevo.store import RunDatabase, library_versions, version_key


@dataclass
class Member:
    id: int
    body: Body
    fitness: float
    params: tuple = ()  # its learned controller (what the end-of-run audit simulates again)


class RunState:
    """One run: its database, its population, and where it is."""

    def __init__(self, cfg: RunConfig, folder: Path, resume: bool, resolved_backend: str, quiet: bool = True):
        self.cfg = cfg
        self.folder = folder
        self.db_path = folder / "run.sqlite"
        self.checkpoint_dir = folder / "checkpoint"
        stored = dict(cfg.deterministic_dict(), backend=resolved_backend)
        exists = self.db_path.exists()
        if exists and stored_run(folder).generations == 0:
            # Nothing of it was completed (e.g. a config that failed in its first generation):
            # starting it again loses nothing, and must not need the folder deleted by hand.
            if not quiet:
                print(f"note: {folder} holds a run that completed no generation; starting it again", file=sys.stderr)
            _remove_run_files(folder)
            exists = False
        if exists and not resume:
            raise UsageError(f"--out: {folder} already holds a run; pass --resume to continue it, or choose another --out")
        make_folder(folder, "--out")
        try:
            self.db = RunDatabase(self.db_path)
        except ValueError as e:
            raise UsageError(f"--resume: {self.db_path}: {e}") from None
        except Exception as e:  # sqlite3.DatabaseError: not a database, corrupt
            raise UsageError(f"--resume: {self.db_path} is not a readable run database ({e})") from None
        self.population: list[Member] = []
        self.next_generation = 0
        self.next_id = 0
        self.evaluations = 0
        self.bodies = 0
        self.committed = -1  # the last generation the database holds (-1: none): a resume never computes it again
        previous = self.db.get_meta("config") if exists else None
        if previous is None:
            # The physics a run was simulated with, readable without parsing the config.
            self.db.write_meta(config=stored, seed=cfg.seed, physics=stored["physics_settings"], self_collision=cfg.body.self_collision)
            return
        old = json.loads(previous) if isinstance(previous, str) else previous
        if old.get("config_version") != C.CONFIG_VERSION:
            raise UsageError(f"--resume: {folder} was written by config version {old.get('config_version')}, this mjxevo reads version {C.CONFIG_VERSION}")
        diff = config_differences(old, stored)
        if diff:
            raise UsageError(f"--resume: {folder} was run with a different config ({'; '.join(diff)}); use the same flags or another --out")
        refused = version_change(folder, {version_key(lib): self.db.get_meta(version_key(lib)) for lib in CHECKED_LIBRARIES})
        if refused is not None:
            raise UsageError(refused)
        last = self.db.last_complete_generation()
        if last is not None:
            # The database is the run's whole state: a generation is one transaction, so the
            # last one it holds is complete, and everything a resume needs is in its rows (the
            # template a template backend grew is in its growth log, `mjxevo.run.growths`).
            # Nothing committed is deleted or computed again.
            self.committed = last
            self.load(last)

    def load(self, generation: int) -> None:
        """Hold the run as it stood after its committed ``generation`` (-1: before its first):
        that generation's population, the evaluations and bodies so far, the next id."""
        if generation < 0:
            self.population, self.next_generation, self.next_id, self.evaluations, self.bodies = [], 0, 0, 0, 0
            return
        rows = self.db.load_population(generation)
        self.population = [Member(int(r["id"]), Body.from_json(r["genotype"]), float(r["fitness"]), tuple(r["learned_params"] or ()))
                           for r in rows]
        stats = self.db.generation_row(generation)
        self.evaluations, self.bodies = int(stats["evaluations"]), int(stats["bodies"])
        self.next_id = self.db.max_individual_id(up_to=generation) + 1
        self.next_generation = generation + 1

    def legacy_checkpoint(self) -> dict | None:
        """The array state of this run's newest orbax checkpoint, which runs written before the
        growth log (`mjxevo.run.growths`) kept their template in; None where there is none."""
        found = latest_checkpoint(self.checkpoint_dir) if any(self.checkpoint_dir.glob("gen-*")) else None
        return None if found is None else found[1]

    @property
    def done(self) -> bool:
        return self.next_generation > self.cfg.generations


RESUMABLE_CHANGES = {"generations", "audit"}  # a resumed run may be extended, and audited or not

# A run resumed on another MuJoCo C or MJX (MuJoCo Warp is bundled in mujoco-mjx) is not the
# uninterrupted run: 30-s evolved gaits are chaotic, and 4.2 against 4.0.1 moves their fitness by
# up to 0.24 m (bench/RESULTS.md).
CHECKED_LIBRARIES = ("mujoco", "mujoco-mjx")
# Libraries whose change a resume only warns about: the learners' numbers (JAX, jaxlib) and MuJoCo
# Warp's (warp-lang, on a GPU) may part in the last digits, so the resumed run may part from the
# uninterrupted one; a B=1 run on MuJoCo C does not depend on them at all.
WARNED_LIBRARIES = ("jax", "jaxlib", "warp-lang")


def version_change(folder: Path, stored: dict[str, str | None]) -> str | None:
    """The one-line refusal of a resume whose stored MuJoCo versions (meta keys, as
    ``stored_run`` reads them) differ from this process's; None when they agree, or when the
    database stores none (written before they were stored: `unknown_versions`)."""
    if unknown_versions(stored):
        return None
    running = library_versions()
    keys = [version_key(lib) for lib in CHECKED_LIBRARIES]
    changed = [(lib, stored.get(k), running.get(k)) for lib, k in zip(CHECKED_LIBRARIES, keys) if stored.get(k) != running.get(k)]
    if not changed:
        return None
    was = ", ".join(f"{lib} {old}" for lib, old, _ in changed)
    now = ", ".join(f"{lib} {new or '(not installed)'}" for lib, _, new in changed)
    pins = " ".join(f"{lib}=={old}" for lib, old, _ in changed if old is not None)
    return (f"--resume: {folder} was run with {was}, this Python has {now} (a run continued on another MuJoCo is not the "
            f"uninterrupted run): install the stored version{'s' if len(changed) > 1 else ''} (pip install {pins}) to resume it, "
            "or start a new run in another --out")


def unknown_versions(stored: dict[str, str | None]) -> bool:
    """Whether a database stores no MuJoCo version (written before they were stored)."""
    return all(stored.get(version_key(lib)) is None for lib in CHECKED_LIBRARIES)


def check_versions(states: list["StoredRun"], quiet: bool = False) -> None:
    """Before a resume opens anything: the first run whose stored MuJoCo versions differ from
    this process's is a UsageError (`version_change`); a run that stores none resumes, with a
    one-line note (unless ``quiet``).  Runs that completed no generation start again anyway."""
    resumed = [st for st in states if st.config is not None and st.generations > 0]
    for st in resumed:
        refused = version_change(st.folder, st.versions)
        if refused is not None:
            raise UsageError(refused)
    if quiet:
        return
    running = library_versions()
    changes: dict[tuple, list[StoredRun]] = {}  # one line per change, however many runs share it
    for st in resumed:
        changed = [(lib, st.versions.get(version_key(lib)), running.get(version_key(lib))) for lib in WARNED_LIBRARIES]
        changed = tuple((lib, was, now) for lib, was, now in changed if was is not None and was != now)
        if changed:
            changes.setdefault(changed, []).append(st)
    for changed, runs in changes.items():
        print(f"warning: {_names(runs)} {'was' if len(runs) == 1 else 'were'} run with " + ", ".join(f"{lib} {was}" for lib, was, _ in changed)
              + ", this Python has " + ", ".join(f"{lib} {now or '(not installed)'}" for lib, _, now in changed)
              + ": the learners' (and on a GPU MuJoCo Warp's) last digits may differ, so a resumed run may part from the "
              "uninterrupted one", file=sys.stderr)
    old = [st for st in resumed if unknown_versions(st.versions)]
    if old:
        names = _names(old)
        print(f"warning: {names} store{'s' if len(old) == 1 else ''} no MuJoCo version (written before runs stored it): resuming on "
              + ", ".join(f"{lib} {running.get(version_key(lib))}" for lib in CHECKED_LIBRARIES)
              + "; whether the run began on these is not known", file=sys.stderr)


def _names(runs: list["StoredRun"]) -> str:
    """The first three runs' folders, and how many more."""
    return ", ".join(str(st.folder) for st in runs[:3]) + (f" and {len(runs) - 3} more" if len(runs) > 3 else "")


def config_differences(stored, asked, path: str = "") -> list[str]:
    """Every difference between two stored-config dicts ('path: stored X, asked Y'), except
    the ones a resumed run may change."""
    if isinstance(stored, dict) and isinstance(asked, dict):
        out = []
        for k in sorted(set(stored) | set(asked)):
            if k in RESUMABLE_CHANGES:
                continue
            if k not in stored and asked.get(k) in (0, None, False):
                continue  # a setting added since the run was stored, at its default (off / 0)
            out += config_differences(stored.get(k), asked.get(k), f"{path}.{k}" if path else k)
        return out
    if isinstance(stored, (list, tuple)) and isinstance(asked, (list, tuple)):
        stored, asked = list(stored), list(asked)
    return [] if stored == asked else [f"{path}: stored {stored!r}, asked {asked!r}"]


def check_folder(folder: Path, flag: str) -> None:
    """A one-line UsageError when a file stands where ``folder`` or one of its parents would be."""
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise UsageError(f"{flag} {folder}: {'it' if p == folder else p} is a file, not a folder")


def check_output_file(path: Path, flag: str) -> None:
    """A one-line UsageError when an output file's name is a folder, or a file stands where
    one of its folders would be."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder; give a file name")
    check_folder(path.parent, flag)


def make_folder(folder: Path, flag: str) -> None:
    """mkdir -p, with a one-line UsageError when a file (or no permission) is in the way."""
    check_folder(folder, flag)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {folder}: cannot create the folder ({e.strerror or e})") from None


@dataclass(frozen=True)
class StoredRun:
    folder: Path
    config: dict | None  # meta 'config' (None: never written)
    generations: int  # completed generations
    versions: dict[str, str | None] = field(default_factory=dict)  # meta's versions of CHECKED_ and WARNED_LIBRARIES (None: not stored)


def stored_run(folder: Path) -> StoredRun:
    """A run folder's stored config and completed generations; UsageError when its database
    cannot be read.  Opened read-write (never created) so that SQLite can roll back the hot
    journal a kill -9 during a commit leaves, as RunDatabase would."""
    db = folder / "run.sqlite"
    try:
        conn = sqlite3.connect(f"file:{db.absolute()}?mode=rw", uri=True, timeout=30)
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            meta = conn.execute("SELECT value FROM meta WHERE key = 'config'").fetchone() if "meta" in tables else None
            keys = [version_key(lib) for lib in CHECKED_LIBRARIES + WARNED_LIBRARIES]
            versions = dict.fromkeys(keys)
            if "meta" in tables:
                versions.update(conn.execute(f"SELECT key, value FROM meta WHERE key IN ({', '.join('?' * len(keys))})", keys).fetchall())
            done = conn.execute("SELECT COUNT(*) FROM generations").fetchone()[0] if "generations" in tables else 0
        finally:
            conn.close()
        config = json.loads(meta[0]) if meta is not None else None
    except (sqlite3.Error, json.JSONDecodeError) as e:
        raise UsageError(f"{db} is not a readable run database ({e})") from None
    return StoredRun(folder, config, int(done), versions)


def _remove_run_files(folder: Path) -> None:
    for name in ("run.sqlite", "run.sqlite-journal", "run.sqlite-wal", "run.sqlite-shm"):
        (folder / name).unlink(missing_ok=True)
    shutil.rmtree(folder / "checkpoint", ignore_errors=True)


def save_checkpoint(folder: Path, generation: int, state: dict) -> None:
    """Orbax checkpoint of an array state (runs no longer write one: the database and the growth
    log hold what a resume needs; bench_stream times it)."""
    import orbax.checkpoint as ocp  # heavy (orbax, JAX): loaded late on purpose, only where a checkpoint is written or read

    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"gen-{generation:06d}"
    if target.exists():
        shutil.rmtree(target)
    ocp.PyTreeCheckpointer().save(target.absolute(), {k: np.asarray(v) for k, v in state.items()})
    for old in sorted(folder.glob("gen-*"))[:-2]:  # keep the newest two
        shutil.rmtree(old, ignore_errors=True)


def latest_checkpoint(folder: Path) -> tuple[int, dict] | None:
    import orbax.checkpoint as ocp  # heavy (orbax, JAX): loaded late on purpose, only where a checkpoint is written or read

    for path in sorted(folder.glob("gen-*"), reverse=True):
        try:
            state = ocp.PyTreeCheckpointer().restore(path.absolute())
            return int(path.name.split("-")[1]), {k: np.asarray(v) for k, v in state.items()}
        except Exception:  # a partial or corrupt checkpoint: try the previous one
            continue
    return None
