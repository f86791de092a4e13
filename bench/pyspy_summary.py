"""Summarise a py-spy ``record -f raw`` file (one line per distinct stack, ending with its sample
count): the share of samples in which each function appears (inclusive), the share of the
innermost frames (exclusive), and the same for files.

    python bench/pyspy_summary.py profile.txt --top 25 --out profile.json

Prints two tables and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path

FRAME = re.compile(r"^(?P<func>.*?) \((?P<file>.*?)(?::(?P<line>\d+))?\)$")


def parse(path: Path):
    """(frames, samples) per stack: frames outermost first, each 'func (file)'."""
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = []
        for frame in stack.split(";"):
            m = FRAME.match(frame.strip())
            frames.append(f"{m['func']} ({Path(m['file']).name})" if m else frame.strip())
        yield frames, int(count)


def summarise(path: Path, top: int) -> dict:
    inclusive, exclusive, total = Counter(), Counter(), 0
    for frames, n in parse(path):
        total += n
        for f in set(frames):
            inclusive[f] += n
        if frames:
            exclusive[frames[-1]] += n
    share = lambda c: [(k, round(100 * v / max(total, 1), 1)) for k, v in c.most_common(top)]  # noqa: E731
    return dict(samples=total, inclusive_percent=share(inclusive), exclusive_percent=share(exclusive))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("profile", type=Path)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    res = summarise(a.profile, a.top)
    for key in ("inclusive_percent", "exclusive_percent"):
        print(f"{key} of {res['samples']} samples")
        for name, pct in res[key]:
            print(f"  {pct:5.1f} %  {name}")
    if a.out:
        a.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
