"""Whether two study (or run) folders hold the same databases: every *.sqlite under A against
the one at the same path under B, table by table and row by row, leaving out the columns that
measure time or name the machine (wall_s, evals_per_s, cpu_s, ...).

    python bench/compare_databases.py A/ B/          # exit 0 and a summary when equal, else 1 and the tables that differ
    python bench/compare_databases.py --kept A/ B/   # every row of A is in B (B may hold more): what A committed, B kept

Used for: a kill -9 resumed study against the same study uninterrupted (gpu_session.sh
resume9), the rows a killed study had committed against the same folder after its resume
(``--kept``: on a GPU, where MuJoCo Warp is not run-to-run deterministic, the check that
holds), and databases before and after a refactor (issue 30).
"""
import sqlite3, sys
from collections import Counter
from pathlib import Path
IGNORE = ("wall", "seconds", "_s", "time", "evals_per_s", "created", "version", "cpu", "host", "started", "finished", "elapsed")
def rows(db):
    c = sqlite3.connect(db)
    out = {}
    for (t,) in c.execute("select name from sqlite_master where type='table' order by name"):
        cols = [r[1] for r in c.execute(f"pragma table_info({t})")]
        keep = [k for k in cols if not any(s in k.lower() for s in IGNORE)]
        out[t] = (keep, [tuple(r) for r in c.execute(f"select {','.join(keep) or '1'} from {t}")])
    return out
kept = "--kept" in sys.argv
a, b = (Path(x) for x in [x for x in sys.argv[1:] if x != "--kept"])
dbs = sorted(p.relative_to(a) for p in a.rglob("*.sqlite"))
assert dbs, "no databases"
bad = 0; nrows = 0
for rel in dbs:
    ra, rb = rows(a / rel), rows(b / rel)
    for t in sorted(set(ra) | set(rb)):
        if kept:
            if t in ra and (t not in rb or ra[t][0] != rb[t][0]):
                print("DIFF", rel, t, "missing" if t not in rb else "columns"); bad += 1
            elif t in ra:
                lost = sum((Counter(ra[t][1]) - Counter(rb[t][1])).values())
                if lost:
                    print("DIFF", rel, t, f"{lost} rows of A not in B"); bad += 1
                else:
                    nrows += len(ra[t][1])
            continue
        if t not in ra or t not in rb or ra[t] != rb[t]:
            if t in ra and t in rb and ra[t][0] == rb[t][0]:
                diff = sum(1 for x, y in zip(ra[t][1], rb[t][1]) if x != y) + abs(len(ra[t][1]) - len(rb[t][1]))
            else: diff = "columns"
            print("DIFF", rel, t, diff); bad += 1
        else:
            nrows += len(ra[t][1])
print(f"{len(dbs)} databases, {nrows} {'rows of A kept in B' if kept else 'equal rows'}, {bad} differing tables")
sys.exit(1 if bad else 0)
