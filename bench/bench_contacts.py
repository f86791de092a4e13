"""How often MJX's contact cap (PhysicsConfig.max_contacts) could drop a real contact.

Random bodies (default 5-30 modules, the SPEC's size range up to max_modules) with random
controllers are simulated in one padded MJX batch; after every control tick the number of
active contacts (those that generate force) is recorded.  A tick at the cap is a tick
where a real contact may have been dropped.  Prints a table per terrain and writes JSON.

    python bench/bench_contacts.py --bodies 16 --duration 5 --envs flat,hills --out bench/contacts.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from harness import write_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjxevo.body import random_body  # noqa: E402
from mjxevo.config import PHYSICS_PRESETS, BodyConfig, ControlConfig, FitnessConfig, TerrainConfig  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bodies", type=int, default=16)
    p.add_argument("--min-modules", type=int, default=5)
    p.add_argument("--max-modules", type=int, default=30)
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--envs", default="flat,hills")
    p.add_argument("--physics", default="fast")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--first-ridge", type=float, default=0.3,
                   help="hills: distance of the first ridge from the spawn (m); the study's 1.1 m is out of reach of random controllers in 5 s")
    p.add_argument("--out", type=Path, default=Path("bench/contacts.json"))
    a = p.parse_args()

    import jax

    from mjxevo.sim.backends.mjx_backend import MjxSimulator

    physics = PHYSICS_PRESETS[a.physics]
    cap = physics.max_contacts
    rng = np.random.default_rng(a.seed)
    bodies = [random_body(rng, int(rng.integers(a.min_modules, a.max_modules + 1)), 4, geometry=BodyConfig().geometry) for _ in range(a.bodies)]
    learned = rng.random((a.bodies, 40)).astype(np.float32)
    result = {"bench": "contacts", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "device": str(jax.devices()[0].device_kind),
              "argv": sys.argv[1:], "physics": dataclasses.asdict(physics), "rows": []}
    print(f"{'env':6} {'modules':>7} {'max active':>10} {'median':>6} {'ticks at cap':>12}   (cap {cap})")
    for env in a.envs.split(","):
        sim = MjxSimulator(BodyConfig(), TerrainConfig(env, first_ridge=a.first_ridge), physics, ControlConfig(duration=a.duration), FitnessConfig(), batch_size=a.bodies)
        _, _, _, counts = sim.rollout(sim.stack(bodies), learned, record=True)
        counts = np.asarray(counts)  # [bodies, ticks]
        for b, c in zip(bodies, counts):
            row = dict(env=env, modules=b.n_modules, max_active=int(c.max()), median_active=float(np.median(c)),
                       ticks_at_cap=int((c >= cap).sum()), ticks=int(len(c)))
            result["rows"].append(row)
        per_env = [r for r in result["rows"] if r["env"] == env]
        for r in sorted(per_env, key=lambda r: r["modules"]):
            print(f"{env:6} {r['modules']:7d} {r['max_active']:10d} {r['median_active']:6.0f} {r['ticks_at_cap']:7d}/{r['ticks']}")
        total = sum(r["ticks_at_cap"] for r in per_env), sum(r["ticks"] for r in per_env)
        print(f"{env:6} all: {total[0]} of {total[1]} ticks at the cap ({100 * total[0] / total[1]:.2f} %)")
        a.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
