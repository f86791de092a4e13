"""Can a stream's learners run as one call instead of one per chunk, with the same numbers?

A steady step of paper.toml holds 60 BO chunks (30 B=30 and 30 B=50 runs, 10 bodies each); each
chunk's tell and next propose are two jitted calls of its own, ~90 x 2 calls in series on the
device (~0.35 s of every ~3.5-s step on an H100, bench_gpu_step 2026-12-25).  Here K chunks of one
config are stepped (tell the last candidates, then propose the next) once chunk by chunk, as the
stream does today, and once as one ``jax.vmap`` over the K stacked states.  Reported per K: the
wall time of each way (dispatch to ready, best of --repeats) and whether every chunk's proposal and
state are equal bit for bit (the batched path is only worth having if they are: a chunk's
results must not depend on what else is batched with it, or a resumed study would part).
Then the production path (`lifetime.learn_together`: every chunk's step in stacks of exactly
`lifetime.LEARNER_STACK`, padded, whatever it is stacked with): its time for the K chunks, and
whether each chunk's proposal and state are equal bit for bit when the K are stacked together in
their order, in the reverse order, and each alone (its own padded stack).

    python bench/bench_learner_batching.py --chunks 1,30,90 --out learner-batching.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from datetime import date
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from harness import Table, write_json  # noqa: E402

from mjxevo import lifetime  # noqa: E402
from mjxevo.learn import BOConfig, bo  # noqa: E402


def chunk_state(config: BOConfig, bodies: int, seed: int) -> bo.BOState:
    """A chunk past its Latin-hypercube rows: mixed dimensions, 10..budget-1 observations."""
    rng = np.random.default_rng(seed)
    dims = 5 * rng.integers(1, 9, bodies)
    state = bo.init(jax.random.key(seed), bo.dim_mask_for(dims, 40), config)
    n = int(rng.integers(config.n_init, config.budget - 1))
    mask = np.asarray(state.dim_mask, np.float32)
    X = np.zeros(state.X.shape, np.float32)
    X[:, :n] = rng.uniform(size=(bodies, n, 40)) * mask[:, None, :]
    y = np.zeros(state.y.shape, np.float32)
    y[:, :n] = rng.normal(size=(bodies, n)) * 0.1
    return state.__class__(**{**state.__dict__, "X": jnp.asarray(X), "y": jnp.asarray(y),
                              "count": jnp.full((bodies,), n, jnp.int32)})


class _Pending:
    """What `lifetime.learn_together` reads of a chunk's proposal: its pending step."""

    def __init__(self, step):
        self.step = step


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--chunks", default="1,30,90", help="K values: chunks stepped together")
    p.add_argument("--bodies", type=int, default=10, help="bodies per chunk (a run's offspring)")
    p.add_argument("--budgets", default="30,50")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "learner-batching.json")
    a = p.parse_args()
    rows = []
    table = Table([("budget", 6, "d"), ("chunks", 6, "d"), ("alone s", 8, ".3f"), ("vmap s", 8, ".3f"), ("speedup", 7, ".1f"),
                   ("equal", 5, "s"), ("max |dx|", 9, ".2e"), ("vmap 1st s", 10, ".1f"), ("stacked s", 9, ".3f"),
                   ("stacked equal", 13, "s")])
    lifetime.stacked_learners = lambda: True  # the accelerator's path (also on a CPU, to run this bench there)
    table.print_header()
    for budget in [int(b) for b in a.budgets.split(",")]:
        config = BOConfig(budget=budget)

        def step(state, x, f):
            state = bo.tell(state, x, f)
            return state, bo.propose(state, config)

        batched = jax.jit(jax.vmap(step))
        for k in [int(c) for c in a.chunks.split(",")]:
            states = [chunk_state(config, a.bodies, 1000 * budget + j) for j in range(k)]
            xs = [jnp.asarray(np.random.default_rng(j).uniform(size=(a.bodies, 40)), jnp.float32) for j in range(k)]
            fs = [jnp.asarray(np.random.default_rng(j + 7).normal(size=a.bodies), jnp.float32) for j in range(k)]

            def alone():
                out = []
                for s, x, f in zip(states, xs, fs):  # as the stream: tell, then propose, each its own call
                    s2 = bo.tell_jit(s, x, f)
                    out.append((s2, bo.propose_jit(s2, config)))
                return jax.block_until_ready(out)

            stacked = [jax.tree_util.tree_map(lambda *v: jnp.stack(v), *states), jnp.stack(xs), jnp.stack(fs)]
            t0 = time.perf_counter()
            together = jax.block_until_ready(batched(*stacked))
            first = time.perf_counter() - t0
            ref = alone()
            t_alone, t_vmap = [], []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                alone()
                t_alone.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                jax.block_until_ready(batched(*stacked))
                t_vmap.append(time.perf_counter() - t0)
            equal, dx = True, 0.0
            for j, (s2, x2) in enumerate(ref):
                xv = np.asarray(together[1][j])
                dx = max(dx, float(np.max(np.abs(xv - np.asarray(x2)))))
                equal &= np.array_equal(xv, np.asarray(x2))
                for name in ("X", "y", "count", "best_x", "best_y"):
                    equal &= np.array_equal(np.asarray(getattr(together[0], name)[j]), np.asarray(getattr(s2, name)))

            def production(order):  # each chunk's step through lifetime's stacks, the chunks in this order
                steps = [lifetime.LearnerStep(lifetime._ChunkLearner(states[j], config), xs[j], fs[j]) for j in range(k)]
                proposals = [_Pending(s) for s in steps]
                if order == "alone":
                    out = [s.value() for s in steps]
                else:
                    lifetime.learn_together(proposals if order == "forward" else proposals[::-1])
                    out = [s.value() for s in steps]
                return jax.block_until_ready([(s.learner.state, x) for s, x in zip(steps, out)])

            forward = production("forward")
            t_stacked = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                production("forward")
                t_stacked.append(time.perf_counter() - t0)
            stacked_equal = True
            for other in (production("reverse"), production("alone")):
                for (s1, x1), (s2, x2) in zip(forward, other):
                    stacked_equal &= np.array_equal(np.asarray(x1), np.asarray(x2))
                    for name in ("X", "y", "count", "best_x", "best_y"):
                        stacked_equal &= np.array_equal(np.asarray(getattr(s1, name)), np.asarray(getattr(s2, name)))
            row = dict(budget=budget, chunks=k, bodies=a.bodies, alone_s=min(t_alone), vmap_s=min(t_vmap),
                       equal=bool(equal), max_abs_dx=dx, vmap_first_s=first, stacked_s=min(t_stacked),
                       stacked_equal=bool(stacked_equal), stack=lifetime.LEARNER_STACK)
            rows.append(row)
            table.print_row(budget, k, row["alone_s"], row["vmap_s"], row["alone_s"] / row["vmap_s"], "yes" if equal else "NO", dx, first,
                            row["stacked_s"], "yes" if stacked_equal else "NO")
    dev = jax.devices()[0]
    write_json(a.out, dict(bench="learner_batching", date=str(date.today()), machine=platform.node(), argv=sys.argv[1:],
                           device=dev.device_kind, backend=jax.default_backend(), jax=jax.__version__, rows=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
