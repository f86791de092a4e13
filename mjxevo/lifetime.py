"""Lifetime learning of many bodies at once on a simulator backend.

Glue between `mjxevo.learn` (pure batched BO state) and `mjxevo.sim` (backends): the
bodies of a generation (of every run batched in this process) are cut into chunks of
the backend's fixed batch size, padded so shapes never change (no recompiles), and every
BO step evaluates one candidate per body in a single batched rollout; the first step
evaluates every body's Latin-hypercube rows at once (they depend on nothing learned), so a
body's learning takes `learning_steps` sequential steps, not its budget.  A chunk's learning
is a generator (`chunk_learning`), so one driver can run it alone (`drive`, the lockstep
path) and `mjxevo.stream` can keep the chunks of many runs in flight at once.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from dataclasses import dataclass
from typing import Generator

import jax
import jax.numpy as jnp
import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.config import LEARNERS, LearnConfig  # noqa: F401  (LEARNERS: re-exported, the learners run here)
from mjxevo.learn import bo
from mjxevo.learn.acquisition import MaximiserConfig

MAX_SETS = 8
GENES_PER_SET = 5
D_MAX = MAX_SETS * GENES_PER_SET


@dataclass(frozen=True)
class BodyOutcome:
    fitness: float
    params: np.ndarray  # best learned vector, [learn_dim]
    samples_x: np.ndarray  # [n, learn_dim]
    samples_y: np.ndarray  # [n]
    nonfinite: int


def body_key(seed: int, generation: int, index: int) -> np.ndarray:
    """A body's learning key depends only on its run, generation and place in it."""
    k = jax.random.PRNGKey(seed)
    return np.asarray(jax.random.fold_in(jax.random.fold_in(k, generation), index))


def body_keys(seed: int, generation: int, n: int) -> np.ndarray:
    """``body_key(seed, generation, i)`` for i < n, [n, 2], in one device call.

    One call per body cost ~1.3 ms of host dispatch, i.e. seconds per generation of a
    large lockstep group; the values are the same.
    """
    return np.asarray(_body_keys(np.uint32(seed), np.uint32(generation), n))


@functools.partial(jax.jit, static_argnums=2)
def _body_keys(seed, generation, n: int):
    # Jitted: traced once per n (a run has two: its population and its offspring), where the
    # eager vmap traced it again at every call (~25 ms of every generation's planning).
    base = jax.random.fold_in(jax.random.PRNGKey(seed), generation)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n, dtype=jnp.uint32))


def bo_config(cfg: LearnConfig) -> bo.BOConfig:
    return bo.BOConfig(
        budget=cfg.budget,
        kappa=cfg.kappa,
        length_scale=cfg.length_scale,
        maximiser=MaximiserConfig(n_random=cfg.n_random, n_perturb=cfg.n_perturb),
    )


def learning_steps(cfg: LearnConfig) -> int:
    """Sequential steps of a body's learning: its evaluations, its Latin-hypercube rows
    counted as one step (B=30: 28, B=50: 46; B=1 and evosearch: 1): `LearnConfig.sequential_steps`."""
    return cfg.sequential_steps


def chunk_slices(n_bodies: int, size: int) -> list[slice]:
    """Consecutive chunks of at most ``size`` bodies (the last one may be short)."""
    return [slice(start, min(start + size, n_bodies)) for start in range(0, n_bodies, size)]


def learn_bodies(backend, bodies: list[Body], keys: np.ndarray, cfg: LearnConfig, context: list[Body] = (),
                 on_evaluated=None) -> list[BodyOutcome]:
    """Learn a controller for every body; chunks of ``backend.batch_size`` bodies.

    ``context`` (the current populations) lets a template-based backend grow once for the
    generations ahead.  Without one (generation 0, when nothing has been selected yet) the
    whole generation is the context, so that the first chunk grows the template for every
    chunk after it: otherwise each chunk of a large initial population could cost its own
    compile (4 of them in the first generation of the paper's B=1 group on a GPU).
    ``on_evaluated(n)`` (optional) is called after every batched evaluation of n bodies, so
    that a caller can show progress inside a generation.
    """
    out: list[BodyOutcome] = []
    context = list(context) if len(context) else list(bodies)
    for part in chunk_slices(len(bodies), backend.batch_size):
        handle = backend.prepare(bodies[part], context)
        learning = chunk_learning(bodies[part], keys[part], cfg, backend.batch_size)
        out.extend(drive(learning, _evaluator(backend, handle, part.stop - part.start, on_evaluated)))
    return out


def _evaluator(backend, handle, n_bodies: int, on_evaluated):
    def evaluate(proposal: "Proposal"):
        if proposal.rows == 1:
            result = backend.evaluate(handle, proposal.vectors())
        else:  # the LHS step: each row of every body, in one call (the handle once per row)
            result = joined(backend.evaluate_many(proposal.requests(handle)))
        if on_evaluated is not None:
            on_evaluated(n_bodies * proposal.rows)
        return result

    return evaluate


class Proposal:
    """The controller vectors a chunk's learner proposes, read off the device only when
    `vectors` is first called: one per body ([size, D_MAX] ``x``), or ``rows`` per body
    ([rows, size, D_MAX] ``x``: the Latin-hypercube step).  The learner's tell and propose are
    dispatched without waiting (JAX runs them asynchronously), so a driver can send every
    chunk its results, do other host work while the device (or JAX's CPU threads) computes
    the proposals, and wait only when it hands them to the simulator."""

    __slots__ = ("_x", "_n", "rows", "_vectors")

    def __init__(self, x, n_bodies: int):
        self._x, self._n, self._vectors = x, n_bodies, None  # x: an array, or a `LearnerStep` not yet computed
        self.rows = int(x.shape[0]) if x.ndim == 3 else 1

    @property
    def step(self) -> "LearnerStep | None":
        """The learner step that computes these vectors, while it has not run (`learn_together`)."""
        return self._x if isinstance(self._x, LearnerStep) and not self._x.done else None

    def __len__(self) -> int:
        """Evaluations it asks for: rows x bodies."""
        return self._n * self.rows

    def vectors(self) -> np.ndarray:
        """[rows x bodies, D_MAX] float32: row j's block holds every body's j-th vector."""
        if self._vectors is None:
            x = np.asarray(self._x.value() if isinstance(self._x, LearnerStep) else self._x, np.float32)
            self._vectors = x[: self._n] if self.rows == 1 else x[:, : self._n].reshape(-1, x.shape[-1])
            self._x = None
        return self._vectors

    def requests(self, handle) -> list[tuple[object, np.ndarray]]:
        """One backend request per row, each of the handle's bodies (the same handle ``rows``
        times: a body's result depends only on the body and its vector); `joined` puts their
        results back into the order `vectors` has."""
        v, n = self.vectors(), self._n
        return [(handle, v[j * n : (j + 1) * n]) for j in range(self.rows)]


# ---- a BO chunk's tell + propose, alone or stacked with other chunks' -----------------------------
# A steady step of a study steps ~60 BO chunks (10 bodies each); one tell and one propose per chunk
# are ~120 jitted calls in series, ~1,000 small kernels each on a GPU: 0.35-0.6 s of every step
# (H100/H200, 2026-12-25) against ~0.01 s for one vmapped call over 30 chunks.  On a GPU a vmapped
# call does not give a chunk the numbers it gets alone (XLA compiles another program; up to 0.14
# apart in a proposal), so there every chunk's step runs in a stack of exactly LEARNER_STACK chunks
# (padded with copies), alone or with others: its numbers then do not depend on what it was stacked
# with, in a stream, a lockstep run, a resumed run (bench/bench_learner_batching.py: equal bit for
# bit stacked in order, reversed and alone, 1 and 30 chunks, H100 2026-12-25).  On the CPU a step runs alone, as before (there a vmapped call costs the same).
LEARNER_STACK = 16


def stacked_learners() -> bool:
    """Whether learner steps run in stacks (`LEARNER_STACK`): where JAX computes on an accelerator."""
    return jax.default_backend() != "cpu"


class _ChunkLearner:
    """A chunk's BO state between its steps (a `LearnerStep` advances it)."""

    __slots__ = ("state", "config")

    def __init__(self, state, config):
        self.state, self.config = state, config


class LearnerStep:
    """A chunk's BO step not yet computed: tell ``x``'s results ``f``, then propose the next
    vectors.  `value` computes it (in a stack of its own on an accelerator); `learn_together`
    computes many chunks' steps in shared stacks first."""

    __slots__ = ("learner", "_x", "_f", "_next")
    ndim = 2  # what it yields: [size, D_MAX], one vector per body

    def __init__(self, learner: _ChunkLearner, x, f):
        # x: the vectors these results are of (a step before it has run by then: its vectors were evaluated)
        self.learner, self._x, self._f, self._next = learner, x.value() if isinstance(x, LearnerStep) else x, f, None

    @property
    def done(self) -> bool:
        return self._next is not None

    def key(self) -> tuple:
        """What stacks with what (`_stack_key`)."""
        return _stack_key(self.learner.state, self.learner.config)

    def value(self):
        """The proposed vectors [size, D_MAX] (a device array), computing the step if needed."""
        if self._next is None:
            if stacked_learners():
                _run_stacked([self])
            else:
                self.learner.state = bo.tell_jit(self.learner.state, self._x, self._f)
                self._next = bo.propose_jit(self.learner.state, self.learner.config)
        return self._next


def _stack_key(state, config) -> tuple:
    """What stacks with what: the same config and array shapes (one compiled stacked step)."""
    return (config, state.X.shape, state.X.dtype)


_warming: dict = {}  # _stack_key -> the thread compiling its stacked step


def warm_stacked(state, config) -> threading.Thread | None:
    """On an accelerator, compile the stacked learner step of a state like ``state`` in a thread
    of its own (once per config and shapes), so that its first use does not wait for it: the
    compile (~7 s per config on an H100) then runs beside the first rollouts instead of
    stalling the first BO step (13-16 s of step 2 for B=30 and B=50, H100, 2026-12-25)."""
    if not stacked_learners():
        return None
    key = _stack_key(state, config)
    if key in _warming:
        return _warming[key]
    x = jnp.zeros(state.best_x.shape, state.X.dtype)
    f = jnp.zeros(state.best_y.shape, state.y.dtype)
    n = LEARNER_STACK
    thread = threading.Thread(target=lambda: _tell_propose_stacked(config, (state,) * n, (x,) * n, (f,) * n),
                              name="warm-learner-stack", daemon=True)
    _warming[key] = thread
    thread.start()
    return thread


def learn_together(proposals) -> int:
    """Compute the pending learner steps of many chunks' proposals (``lifetime.Proposal``) at
    once, in stacks of `LEARNER_STACK` on an accelerator; on the CPU each alone, as before.
    Either way they are only dispatched (JAX computes them while the host goes on) and read
    when the simulator needs the vectors.  Returns the stacked calls made."""
    pending = [p.step for p in proposals if p is not None and p.step is not None]
    if not stacked_learners():
        for step in pending:
            step.value()
        return 0
    groups: dict = {}
    for step in pending:
        groups.setdefault(step.key(), []).append(step)
    launched = 0
    for steps in groups.values():
        for k in range(0, len(steps), LEARNER_STACK):
            _run_stacked(steps[k : k + LEARNER_STACK])
            launched += 1
    return launched


def _run_stacked(steps: list[LearnerStep]) -> None:
    """One stacked call for up to LEARNER_STACK steps of one `LearnerStep.key`, padded with copies
    of the first (their results dropped)."""
    pad = LEARNER_STACK - len(steps)
    inputs = [(s.learner.state, s._x, s._f) for s in steps]
    inputs += [inputs[0]] * pad
    states, xs = _tell_propose_stacked(steps[0].learner.config, *map(tuple, zip(*inputs)))
    for s, state, x in zip(steps, states, xs):
        s.learner.state, s._next = state, x


@functools.partial(jax.jit, static_argnums=0)
def _tell_propose_stacked(config, states, xs, fs):
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)

    def one(state, x, f):
        state = bo.tell(state, x, f)
        return state, bo.propose(state, config)

    out, nxt = jax.vmap(one)(stacked, jnp.stack(xs), jnp.stack(fs))
    n = len(states)
    return tuple(jax.tree_util.tree_map(lambda a: a[j], out) for j in range(n)), tuple(nxt[j] for j in range(n))


def joined(results: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The (fitness, nonfinite) of a proposal's `requests`, concatenated in their order."""
    if len(results) == 1:
        return results[0]
    return np.concatenate([f for f, _ in results]), np.concatenate([b for _, b in results])


# A chunk's learning as a resumable computation: it yields the controller vectors it wants
# evaluated (a `Proposal`: one per body, or its Latin-hypercube rows per body at once) and is
# sent (fitness, nonfinite) back, each [len(proposal)] in the order of `Proposal.vectors`;
# its return value is the chunk's outcomes.  `drive`
# runs one to the end against one backend handle (the lockstep path); mjxevo.stream keeps
# many in flight and merges their requests into one rollout per step.
ChunkLearning = Generator[Proposal, "tuple[np.ndarray, np.ndarray]", "list[BodyOutcome]"]


def drive(learning: ChunkLearning, evaluate) -> list[BodyOutcome]:
    """Run a chunk's learning to the end with ``evaluate(proposal) -> (fitness, nonfinite)``."""
    try:
        x = next(learning)
        while True:
            x = learning.send(evaluate(x))
    except StopIteration as done:
        return done.value


def chunk_learning(bodies: list[Body], keys: np.ndarray, cfg: LearnConfig, size: int) -> ChunkLearning:
    """Learn one chunk of bodies in a learner state of ``size`` rows (padding rows repeat
    body 0's key and dimension; they are never evaluated).

    The learner's arrays are shaped by ``size`` alone, never by what else shares a
    rollout: batched BO is not bit-for-bit batch-size invariant (matmul rounding differs
    with the batch shape and 27 UCB steps amplify it), so a chunk gives the same results
    only in a state of the same size.
    """
    n_real = len(bodies)
    if not 1 <= n_real <= size:
        raise ValueError(f"chunk of {n_real} bodies: allowed 1..{size}")
    dims = np.array([b.learn_dimension(GENES_PER_SET) for b in bodies] + [0] * (size - n_real))
    dims[n_real:] = dims[0]
    dim_mask = np.arange(D_MAX)[None, :] < dims[:, None]
    nonfinite = np.zeros(size, int)

    def objective(x):
        """Yield ``x`` ([size, D_MAX], or [rows, size, D_MAX]); the fitness of the same shape
        less the last axis (padding rows 0)."""
        proposal = Proposal(x, n_real)
        f, bad = yield proposal
        rows = proposal.rows
        nonfinite[:n_real] += np.asarray(bad).reshape(rows, n_real).sum(axis=0)
        full = np.zeros((rows, size))
        full[:, :n_real] = np.asarray(f).reshape(rows, n_real)
        return full if x.ndim == 3 else full[0]

    if cfg.learner == "evosearch":
        genes = _inherited_batch(bodies, dims, size)
        f = yield from objective(genes)
        xs, ys, best_x, best_y = genes[:, None, :], f[:, None], genes, f
    else:
        config = bo_config(cfg)
        all_keys = np.concatenate([keys, np.repeat(keys[:1], size - n_real, axis=0)])
        state = bo.init_from_keys_jit(jnp.asarray(all_keys), jnp.asarray(dim_mask), config)
        if cfg.lamarckian and config.budget > 1:
            # The inherited (written-back) controller is the body's first sample.
            first = _inherited_batch(bodies, dims, size)
            design = state.initial_design.at[:, 0].set(jnp.asarray(first, state.initial_design.dtype))
            state = dataclasses.replace(state, initial_design=design)
        steps = config.budget
        if steps > 1:
            warm_stacked(state, config)
        if config.n_init > 1:
            # The LHS rows depend on nothing learned: every row of every body in one step, then
            # told one by one in their order, as `propose` hands them out (the same GP data).
            x = jnp.swapaxes(state.initial_design[:, : config.n_init], 0, 1)  # [n_init, size, D_MAX]
            f = yield from objective(x)
            for j in range(config.n_init):
                state = bo.tell_jit(state, x[j], jnp.asarray(f[j], state.y.dtype))
            steps -= config.n_init
        learner = _ChunkLearner(state, config)
        x = bo.propose_jit(state, config) if steps else None
        for i in range(steps):
            f = yield from objective(x)  # read off the device when the simulator needs it
            f = jnp.asarray(f, state.y.dtype)
            if i + 1 < steps:  # tell these results and propose the next vectors: later, maybe with other chunks
                x = LearnerStep(learner, x, f)
            else:
                learner.state = bo.tell_jit(learner.state, x.value() if isinstance(x, LearnerStep) else x, f)
        state = learner.state
        xs, ys = np.asarray(state.X, float), np.asarray(state.y, float)
        best_x, best_y = np.asarray(state.best_x, float), np.asarray(state.best_y, float)
    outcomes = []
    for i in range(n_real):
        d = int(dims[i])
        fit = float(best_y[i]) if np.isfinite(best_y[i]) else 0.0
        outcomes.append(BodyOutcome(fit, best_x[i, :d].copy(), xs[i, :, :d].copy(), ys[i].copy(), int(nonfinite[i])))
    return outcomes


def _inherited_batch(bodies: list[Body], dims: np.ndarray, size: int) -> np.ndarray:
    """[size, D_MAX] inherited genes of each body (padding rows repeat body 0)."""
    genes = np.zeros((size, D_MAX), np.float32)
    for i, b in enumerate(bodies):
        genes[i, : dims[i]] = _inherited(b)[: dims[i]]
    genes[len(bodies) :] = genes[0]
    return genes


def _inherited(body: Body) -> np.ndarray:
    """The body's own genes for the sets it uses, flattened in used-set order."""
    genes = np.asarray(body.controller_genes, float)
    return genes[body.used_controller_sets() or [0]].reshape(-1)


def write_back(body: Body, params: np.ndarray) -> Body:
    """Lamarckian inheritance: store learned parameters into the body's genes."""
    out = body.copy()
    genes = np.array(out.controller_genes, float)
    used = body.used_controller_sets() or [0]
    genes[used] = np.asarray(params, float).reshape(len(used), GENES_PER_SET)
    out.controller_genes = genes
    return out
