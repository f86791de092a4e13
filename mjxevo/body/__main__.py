"""python -m mjxevo.body: export a random or given body as MJCF (open it in MuJoCo's viewer).

    python -m mjxevo.body --seed 3 --modules 10 --env hills --mjcf body.xml --json body.json
    python -m mjxevo.body --genotype body.json --env flat --mjcf body.xml
    python -m mujoco.viewer --mjcf body.xml
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from mjxevo.body.genotype import Body, random_body
from mjxevo.body.mjcf import body_to_mjcf
from mjxevo.config import DEFAULT_PHYSICS, PHYSICS_PRESETS, TERRAINS, BodyConfig, TerrainConfig, physics_preset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjxevo.body", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modules", type=int, default=10, help="modules of a random body, core included (1..max)")
    p.add_argument("--controllers", type=int, default=1, help="parameter sets a hinge may index")
    p.add_argument("--genotype", type=Path, help="export this body JSON instead of a random body")
    p.add_argument("--env", default="flat", help=f"terrain: {', '.join(TERRAINS)}")
    p.add_argument("--physics", default=DEFAULT_PHYSICS, help=f"preset: {', '.join(PHYSICS_PRESETS)}")
    p.add_argument("--mjcf", type=Path, help="write the MJCF here (default: stdout)")
    p.add_argument("--json", type=Path, help="also write the genotype JSON here")
    a = p.parse_args(argv)
    body_cfg = BodyConfig()
    try:
        if a.env not in TERRAINS:
            raise ValueError(f"--env {a.env!r}: allowed {', '.join(TERRAINS)}")
        physics = physics_preset(a.physics)
        if a.genotype is not None:
            body = Body.from_json(a.genotype.read_text())
        else:
            if not 1 <= a.modules <= body_cfg.max_modules:
                raise ValueError(f"--modules {a.modules}: allowed 1..{body_cfg.max_modules}")
            if a.controllers < 1:
                raise ValueError(f"--controllers {a.controllers}: must be >= 1")
            body = random_body(np.random.default_rng(a.seed), a.modules, a.controllers)
        if not body.is_valid():
            raise ValueError("the genotype is not a valid body (overlapping modules or bad controller index)")
        xml = body_to_mjcf(body, body_cfg, TerrainConfig(a.env), physics)
    except (ValueError, KeyError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.mjcf:
        a.mjcf.write_text(xml)
    else:
        sys.stdout.write(xml)
    if a.json:
        a.json.write_text(body.to_json())
    print(f"body: {body.n_modules} modules, {body.n_hinges} hinges", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
