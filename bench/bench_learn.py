"""Time one BO step (GP fit + UCB maximisation + tell) for batches of bodies.

    python bench/bench_learn.py            # batches 100, 1000, 10000 (GPU)
    python bench/bench_learn.py --quick    # small sizes, fine on CPU

Setting: D_max = 40, N_max = budget = 50, every body after 25 observations, default
maximiser (10k random, 10+10 refined starts, 10k perturbations).  Writes JSON (--out).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjxevo.learn import BOConfig, MaximiserConfig, bo
from harness import write_json  # noqa: E402  (bench/ on the path)


def make_state(batch, config, d_max, n_obs, seed=0):
    dims = 5 * (1 + np.arange(batch) % 8)  # mixed dimensions 5..40, like a real population
    mask = bo.dim_mask_for(dims, d_max)
    state = bo.init(jax.random.key(seed), mask, config)
    rng = np.random.default_rng(seed)
    X = np.zeros((batch, config.budget, d_max), np.float32)
    X[:, :n_obs] = rng.uniform(size=(batch, n_obs, d_max)) * np.asarray(mask)[:, None, :]
    y = np.zeros((batch, config.budget), np.float32)
    y[:, :n_obs] = -np.sum((X[:, :n_obs] - 0.5) ** 2, -1)
    return state.__class__(**{**state.__dict__, "X": jnp.asarray(X), "y": jnp.asarray(y),
                              "count": jnp.full((batch,), n_obs, jnp.int32)})


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true", help="small sizes (CPU smoke test)")
    p.add_argument("--sizes", type=int, nargs="*", help="override batch sizes")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="bench/learn.json")
    args = p.parse_args()
    d_max, n_obs = 40, 25
    if args.quick:
        sizes = args.sizes or [4, 16]
        maximiser = MaximiserConfig(n_random=1000, n_perturb=1000, candidate_chunk=500)
    else:
        sizes = args.sizes or [100, 1000, 10_000]
        maximiser = MaximiserConfig()
    config = BOConfig(budget=50, maximiser=maximiser)

    @jax.jit
    def step(state):
        x = bo.propose(state, config)
        return bo.tell(state, x, -jnp.sum((x - 0.5) ** 2, -1))

    rows = []
    for batch in sizes:
        state = make_state(batch, config, d_max, n_obs)
        t0 = time.perf_counter()
        jax.block_until_ready(step(state))
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(step(state))
            times.append(time.perf_counter() - t0)
        best = min(times)
        rows.append(dict(batch=batch, step_s=best, per_body_ms=1e3 * best / batch,
                         first_call_s=compile_s))
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); D_max={d_max}, "
          f"N_max={config.budget}, observations={n_obs}, n_random={maximiser.n_random}, "
          f"n_perturb={maximiser.n_perturb}")
    print(f"{'batch':>8} {'step s':>10} {'ms/body':>10} {'first call s':>13}")
    for r in rows:
        print(f"{r['batch']:>8} {r['step_s']:>10.4f} {r['per_body_ms']:>10.4f} {r['first_call_s']:>13.2f}")
    out = dict(device=jax.devices()[0].device_kind, backend=jax.default_backend(),
               jax=jax.__version__, host=platform.node(), d_max=d_max, n_max=config.budget,
               n_obs=n_obs, maximiser=maximiser.__dict__, quick=args.quick, rows=rows)
    write_json(Path(args.out), out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
