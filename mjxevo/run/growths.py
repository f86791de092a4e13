"""The growth log of a shared template: every template a template backend grew, and when.

A template backend (MJX, MuJoCo Warp, the hybrid's GPU share) writes every body into one
template that grows as the populations change (`TemplateHost.fit`), and a body's physics
depends on the template it is written into (its padding) in the last digits.  So a resumed
study gives the uninterrupted one only if its template grows exactly as it grew there: the
same template at every step.  The growths are made by the runs' generation starts, most of
which a resume does not compute again (their generations are committed), so the resume
cannot grow the template itself; it reads what the template became, and when, here.

One record per moment the template grew (`Growth`): its growth count after it, the moment
(``at``: a stream's (step, phase), the lockstep path's (generation,)), and the template.  It
is appended, flushed and fsynced before anything uses the grown template, so every growth
that any committed row depends on is on disk.  Each run folder of the backend holds a copy
(`LOG` in its checkpoint folder); a kill between two folders' appends leaves one folder
a record short, and `read` takes the union.  Growths are rare (at most the backend's
``max_templates``, 8), so the log costs nothing a step.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from mjxevo import killpoints
from mjxevo.sim.templates.template import Template

LOG = "template-growths.jsonl"


@dataclass(frozen=True)
class Growth:
    """What a template was after it grew at ``at`` (its ``growths``-th growth)."""

    growths: int
    at: tuple[int, ...]
    parents: tuple[int, ...]
    slots: tuple[int, ...]
    tight_parents: tuple[int, ...]
    tight_slots: tuple[int, ...]

    def line(self) -> str:
        return json.dumps({"growths": self.growths, "at": list(self.at), "parents": list(self.parents), "slots": list(self.slots),
                           "tight_parents": list(self.tight_parents), "tight_slots": list(self.tight_slots)}, sort_keys=True)

    @classmethod
    def from_line(cls, text: str) -> "Growth":
        d = json.loads(text)
        return cls(int(d["growths"]), tuple(d["at"]), tuple(d["parents"]), tuple(d["slots"]), tuple(d["tight_parents"]),
                   tuple(d["tight_slots"]))


def of(sim, at: tuple[int, ...]) -> Growth:
    """The template ``sim`` (a `TemplateHost`) holds now, as a record made at ``at``."""
    return Growth(int(sim.template_growths), tuple(at), tuple(sim.template.parents), tuple(sim.template.geom_slots),
                  tuple(sim._tight.parents), tuple(sim._tight.geom_slots))


def apply(sim, growth: Growth) -> None:
    """Make ``sim``'s template the recorded one (what `fit` left it as at that growth)."""
    sim.template = Template(growth.parents, growth.slots)
    sim._tight = Template(growth.tight_parents, growth.tight_slots)
    sim.template_growths = growth.growths
    sim.grown_for = []  # what the growth anticipated sizes the broadphase list only, never a result
    sim._template_changed()


def read(folders: list[Path]) -> list[Growth]:
    """Every record of the folders' logs, once each, by growth count; a torn last line (a kill
    mid-append) is left out.  Two folders that disagree on a growth keep the first's."""
    out: dict[int, Growth] = {}
    for folder in folders:
        path = Path(folder) / LOG
        if not path.exists():
            continue
        for text in path.read_text().splitlines():
            try:
                g = Growth.from_line(text)
            except (ValueError, KeyError, TypeError):
                continue
            out.setdefault(g.growths, g)
    return [out[k] for k in sorted(out)]


def write(folders: list[Path], records: list[Growth], append: bool = True) -> None:
    """Append ``records`` to every folder's log (``append=False``: replace it), each flushed
    and fsynced before this returns."""
    for folder in folders:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / LOG
        target = path if append else path.with_suffix(".tmp")
        with open(target, "a" if append else "w") as fh:
            for g in records:
                fh.write(g.line() + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        if not append:
            os.replace(target, path)
    killpoints.reached("growth")


class GrowthLog:
    """One template backend's log, read at the start of a stream or a group and kept as it
    goes on: `replay` gives the template the moment ``at`` had in the study so far, `record`
    writes what a growth made at ``at``.

    A resume that reaches a growth the log does not hold grows the template itself (its
    generation is computed); one whose growth differs from the log's (a study extended with
    more generations steps otherwise) has left the logged history: the log is cut to what
    still holds and is not replayed further."""

    def __init__(self, sim, folders: list[Path], quiet: bool = True):
        self.sim, self.folders, self.quiet = sim, list(folders), quiet
        self.records = read(self.folders)
        self.diverged = False

    def replay(self, at: tuple[int, ...]) -> None:
        """Before the generation starts at ``at``: the newest logged template of a moment up to
        ``at`` that ``sim`` does not have yet."""
        if self.diverged:
            return
        due = [g for g in self.records if tuple(g.at) <= tuple(at) and g.growths > self.sim.template_growths]
        if due:
            apply(self.sim, due[-1])

    def record(self, at: tuple[int, ...], before: int) -> None:
        """After the generations that start at ``at`` were prepared (the template had ``before``
        growths): log the template if they grew it."""
        if self.sim.template_growths == before:
            return
        now = of(self.sim, at)
        logged = next((g for g in self.records if g.growths == now.growths), None)
        if logged == now:
            return
        if logged is not None:
            # Another history than the logged one from this growth on: keep what came before it.
            self.records = [g for g in self.records if g.growths < now.growths] + [now]
            self.diverged = True
            if not self.quiet:
                print(f"note: the template grew otherwise than its log at growth {now.growths} (a study extended or changed "
                      "since); the log is cut there", file=sys.stderr)
            write(self.folders, self.records, append=False)
            return
        self.records.append(now)
        write(self.folders, [now])
