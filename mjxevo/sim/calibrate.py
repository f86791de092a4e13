"""Which backend, and for ``hybrid`` which split, this machine runs fastest: measured, not a table.

At the start of a run or study, ``--backend auto`` (on a machine with a GPU) and
``--backend hybrid`` (without a given ``gpu_share``) time short rollouts of the run's own
bodies (their initial populations) on each backend that can run here, at the batch the run
will have (a study: the stream's width, one generation of every run):

- MuJoCo C: seconds per body on the hybrid's worker count (its cost grows with the bodies:
  a step of k bodies on W workers costs c x max(k, W) / W);
- the GPU backend (MuJoCo Warp): a step at the run's batch and at a quarter of it (a GPU
  step costs about the same whatever its batch: a + b x k through the two); on a CPU device
  (throughput-bound) one step of at most `CPU_DEVICE_WORLDS` worlds, b = its time per world;

each scaled from `CALIBRATION_DURATION` to the run's simulated seconds.  Then the share f
of each step's bodies on the GPU that minimises max(T_gpu(f n), T_c((1 - f) n)) is weighed
against each backend alone.  Where that model predicts a split at least `HYBRID_MARGIN`
faster than the faster of the two, the split is not taken on the model's word: the hybrid
step itself is timed (`time_split`: actual hybrid rollouts at the run's batch and template,
at the model's share and shares nearer the GPU, beside MuJoCo Warp alone timed the same
way, `SPLIT_DURATION`-s rollouts).  On an H200 the model predicted 6.08 s for 900 hills
bodies (share 0.69) where the hybrid step took 8.30 s and Warp alone 7.34 s: the GPU is
latency-bound (a share for C saves it little time) and the C share runs slower beside the
GPU's host thread than alone (issue 29).  The split is kept only where the timed hybrid
step beats the faster alone (Warp as timed, MuJoCo C as predicted) by `HYBRID_MARGIN`;
else the faster alone (``hybrid`` then runs with a share of 1, Warp only, or 0).  Without
a GPU ``auto`` is MuJoCo C at once (MuJoCo Warp and MJX on a CPU device are emulations,
10-50x slower per step: MJX-NOTES).

The decision is printed with its figures and cached in the output folder
(`CALIBRATION_FILE`, one entry per machine and batch, each with the `CALIBRATION_VERSION`
it was decided by: an entry of another version stays in the file, but is measured again).
What decides a run's results is stored with the run (its config's ``backend`` and
``gpu_share``); a resumed run or study uses the stored decision and measures nothing
(`decide`'s ``stored``), so its database is reproducible whatever this machine measures
today.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjxevo import killpoints
from mjxevo.body.genotype import Body
from mjxevo.config import TerrainConfig
from mjxevo.sim.backends import make_backend
from mjxevo.sim.backends.cpu import MujocoBackend
from mjxevo.sim.backends.hybrid import hybrid_cpu_workers
from mjxevo.sim.interface import BACKENDS, NO_GPU_REASON, accelerator_present, warp_installed

CALIBRATION_FILE = "calibration.json"
CALIBRATION_VERSION = 2  # 2: a split is kept only where the timed hybrid step pays (1: on the model's prediction)
CALIBRATION_DURATION = 1.0  # simulated seconds per timed rollout (the study's are 30)
HYBRID_MARGIN = 0.10  # a split must be predicted at least 10 % faster than the faster backend alone
DISTINCT_BODIES = 64  # distinct bodies a calibration simulates (repeated to fill the batch)
CPU_DEVICE_WORLDS = 16  # MuJoCo Warp on a CPU device: timed at most at this many worlds (it is linear there)
SPLIT_DURATION = 5.0  # simulated seconds of the timed hybrid steps (longer: a step's fixed host work is not scaled 30x)
SPLIT_CANDIDATES = 3  # shares timed as hybrid steps: the model's, and ones nearer the GPU


@dataclass(frozen=True)
class Decision:
    """What a run is simulated with: ``backend`` (resolved, never auto) and, for hybrid, the
    share of each handle's bodies on the GPU; ``reason`` says why (one line)."""

    backend: str
    gpu_share: float | None = None
    reason: str | None = None


@dataclass
class Sample:
    """What the run (or the stream) will simulate: its shared settings and template world,
    each run's terrain and initial bodies, the bodies per step and the handles of one step."""

    settings: object  # SimSettings
    world: TerrainConfig | None
    runs: list  # [(terrain, [Body])]
    batch: int
    handle_sizes: list[int] = field(default_factory=list)

    def key(self, request: str, workers: int | None) -> str:
        """What the calibration's figures depend on besides the machine (its cache key)."""
        bodies = hashlib.sha1("\n".join(b.to_json() for _, bs in self.runs for b in bs[:DISTINCT_BODIES]).encode()).hexdigest()
        text = json.dumps([request, dataclasses.asdict(self.settings), None if self.world is None else dataclasses.asdict(self.world),
                           sorted({json.dumps(dataclasses.asdict(t), sort_keys=True) for t, _ in self.runs}), self.batch,
                           sorted(self.handle_sizes), workers, bodies, CALIBRATION_DURATION], sort_keys=True, default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:16]


def machine() -> dict:
    """What identifies this machine for the cache: host, cores, CPU model, accelerator."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    out = {"host": platform.node(), "cores": len(os.sched_getaffinity(0)), "cpu": cpu}
    try:
        import jax  # heavy: loaded late on purpose (a MuJoCo C run never needs it)

        out["accelerator"] = sorted({d.device_kind for d in jax.devices()}) if jax.default_backend() != "cpu" else []
    except Exception:  # noqa: BLE001  (no JAX device at all: no accelerator)
        out["accelerator"] = []
    return out


def machine_key(m: dict) -> str:
    return hashlib.sha1(json.dumps(m, sort_keys=True).encode()).hexdigest()[:16]


# ---- the measurement -------------------------------------------------------------------------------


def _short(settings, duration: float):
    return dataclasses.replace(settings, control=dataclasses.replace(settings.control, duration=duration))


def _pairs(sample: Sample, n: int) -> list[tuple[TerrainConfig, Body]]:
    """Up to ``n`` distinct (terrain, body) pairs, dealt round-robin over the runs."""
    out, k = [], 0
    while len(out) < n and any(k < len(bs) for _, bs in sample.runs):
        out += [(t, bs[k]) for t, bs in sample.runs if k < len(bs)]
        k += 1
    return out[:n]


def _handles(backend, pairs, rows: int, size: int, context: list[Body], rng) -> list:
    """Requests of ``rows`` rows in all: handles of ``size`` bodies of one terrain, each
    prepared once (at most ~`DISTINCT_BODIES` bodies in all) and repeated."""
    by_terrain: dict[str, list] = {}
    for t, b in pairs:
        by_terrain.setdefault(json.dumps(dataclasses.asdict(t), sort_keys=True), []).append((t, b))
    prepared: dict[tuple[int, int], object] = {}
    distinct = max(1, len(pairs) // size)
    requests, k = [], 0
    while rows > 0:
        n = min(size, rows)
        slot = (k % distinct, n)
        if slot not in prepared:
            group = list(by_terrain.values())[slot[0] % len(by_terrain)]
            chosen = [group[(slot[0] * size + i) % len(group)] for i in range(n)]
            prepared[slot] = backend.prepare([b for _, b in chosen], context, chosen[0][0])
        requests.append((prepared[slot], rng.random((n, 40)).astype(np.float32)))
        rows -= n
        k += 1
    return requests


def _on_cpu_device(gpu: str) -> bool:
    """Whether the GPU backend would run on a CPU device here (MuJoCo Warp or JAX without a GPU)."""
    if gpu == "warp":
        import warp as wp  # heavy: loaded late on purpose, only where MuJoCo Warp is timed

        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
        wp.init()
        return bool(wp.get_preferred_device().is_cpu)
    import jax  # heavy: loaded late on purpose, only where MJX is timed

    return jax.default_backend() == "cpu"


def best_time(fn, reps: int) -> float:
    """The shortest of ``reps`` timed calls of ``fn`` (seconds)."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(sample: Sample, gpu: str | None, cpu_workers: int, duration: float = CALIBRATION_DURATION, log=None,
            cpu_workers_alone: int | None = None) -> dict:
    """Seconds per step at the run's simulated duration: MuJoCo C per body on ``cpu_workers``
    (the hybrid's) and, with ``gpu``, the GPU backend at the run's batch and a quarter of it;
    where these predict a split that pays (MuJoCo Warp; MuJoCo C alone on
    ``cpu_workers_alone``, default every core), the hybrid step itself (`time_split`)."""
    log = log or (lambda msg: None)
    duration = min(duration, sample.settings.control.duration)
    short = _short(sample.settings, duration)
    scale = sample.settings.control.control_steps / short.control.control_steps
    rng = np.random.default_rng(0)
    on_cpu_device = gpu is not None and _on_cpu_device(gpu)
    pairs = _pairs(sample, CPU_DEVICE_WORLDS if on_cpu_device else DISTINCT_BODIES)  # MuJoCo Warp's prepare is slow on a CPU
    out: dict = {"duration": duration, "scale_to_run": scale, "distinct_bodies": len(pairs), "cpu_workers": cpu_workers}
    t0 = time.perf_counter()
    c = MujocoBackend(short, sample.batch, cpu_workers, processes=True)
    try:
        rows = 4 * cpu_workers
        requests = _handles(c, pairs[: max(8, min(len(pairs), 2 * cpu_workers))], rows, max(1, min(sample.handle_sizes or [rows])), [], rng)
        for _ in range(2):  # starts the pool, compiles each body's model in (most) workers
            c.evaluate_many(requests)
        seconds = best_time(lambda: c.evaluate_many(requests), 3)
    finally:
        c.close()
    out["mujoco"] = {"rows": rows, "s": seconds, "s_per_body": seconds * cpu_workers / rows * scale, "calibration_s": time.perf_counter() - t0}
    log(f"  mujoco: {rows} bodies on {cpu_workers} workers in {seconds * 1e3:.1f} ms ({duration:g}-s rollouts)")
    if gpu is None:
        return out
    t0 = time.perf_counter()
    big = min(sample.batch, CPU_DEVICE_WORLDS) if on_cpu_device else sample.batch  # linear on a CPU device
    backend = make_backend(gpu, short, big, workers=1, world=sample.world)
    try:
        # On a GPU a step costs about the same whatever its batch: two sizes give a + b x k.  A
        # CPU device is throughput-bound (a = 0): one size, one program to build.  MJX (only
        # weighed against MuJoCo C at the run's batch, never split) one size: one compile.
        sizes = [big] if on_cpu_device or gpu != "warp" else sorted({big, max(1, big // 4)})
        context = [b for _, bs in sample.runs for b in bs]
        points = {}
        for rows in sizes:
            t1 = time.perf_counter()
            requests = _handles(backend, pairs, rows, max(1, min(sample.handle_sizes or [rows])), context, rng)
            t2 = time.perf_counter()
            backend.evaluate_many(requests)  # builds (captures) the program of this size
            t3 = time.perf_counter()
            points[rows] = best_time(lambda: backend.evaluate_many(requests), 2) * scale
            log(f"  {gpu}: {rows} bodies per step {points[rows] / scale * 1e3:.1f} ms ({duration:g}-s rollouts; "
                f"prepare {t2 - t1:.1f} s, first rollout {t3 - t2:.1f} s)")
    finally:
        backend.close()
    (k1, t1), (k2, t2) = sorted(points.items())[0], sorted(points.items())[-1]
    slope = max(0.0, (t2 - t1) / (k2 - k1)) if k2 > k1 else t2 / k2
    out[gpu] = {"points": {str(k): v for k, v in points.items()}, "a": max(0.0, t1 - slope * k1), "b": slope,
                "device": "cpu" if on_cpu_device else "gpu", "calibration_s": time.perf_counter() - t0}
    if gpu == "warp":
        alone = cpu_workers_alone or len(os.sched_getaffinity(0))
        model, _ = choose(out, gpu, sample.batch, alone, cpu_workers, "hybrid")
        if 0 < model.gpu_share < 1:  # the model predicts a split that pays: time it
            out["split"] = time_split(sample, gpu, split_candidates(model.gpu_share), cpu_workers, pairs, context, log)
    return out


def split_candidates(share: float) -> list[float]:
    """The shares timed as hybrid steps: the model's and `SPLIT_CANDIDATES` - 1 more between it
    and 1 (the model's errors put too much on C: its share runs slower beside the GPU)."""
    k = SPLIT_CANDIDATES
    return sorted({float(np.round(share + (1 - share) * i / k, 2)) for i in range(k)} - {1.0})


def time_split(sample: Sample, gpu: str, shares: list[float], cpu_workers: int, pairs, context, log=None,
               duration: float = SPLIT_DURATION) -> dict:
    """Seconds per step at the run's simulated duration of the hybrid step at each of
    ``shares`` (the study's `HybridBackend`: the C share on ``cpu_workers`` processes beside
    the GPU share, at the run's batch and template) and of ``gpu`` alone, timed the same way
    (the same bodies, handles and rollout length)."""
    log = log or (lambda msg: None)
    duration = min(duration, sample.settings.control.duration)
    short = _short(sample.settings, duration)
    scale = sample.settings.control.control_steps / short.control.control_steps
    size = max(1, min(sample.handle_sizes or [sample.batch]))
    out: dict = {"duration": duration, "scale_to_run": scale, "batch": sample.batch, "cpu_workers": cpu_workers, "hybrid_s": {}}
    t0 = time.perf_counter()
    for share in [1.0] + list(shares):
        rng = np.random.default_rng(0)  # the same requests for every share
        if share >= 1:
            backend = make_backend(gpu, short, sample.batch, workers=1, world=sample.world)
        else:
            backend = make_backend("hybrid", short, sample.batch, workers=cpu_workers, world=sample.world, gpu_share=share,
                                   handle_sizes=sample.handle_sizes)
        try:
            requests = _handles(backend, pairs, sample.batch, size, context, rng)
            for _ in range(2):  # captures the GPU program, starts the pool, compiles each body's model in the workers
                backend.evaluate_many(requests)
            seconds = best_time(lambda: backend.evaluate_many(requests), 3) * scale
        finally:
            backend.close()
        if share >= 1:
            out[f"{gpu}_s"] = seconds
        else:
            out["hybrid_s"][f"{share:g}"] = seconds
        log(f"  {'hybrid at share ' + format(share, 'g') if share < 1 else gpu + ' alone'}: {sample.batch} bodies per step "
            f"{seconds / scale * 1e3:.1f} ms ({duration:g}-s rollouts), {seconds:.2f} s at the run's duration")
    out["calibration_s"] = time.perf_counter() - t0
    return out


# ---- the choice ------------------------------------------------------------------------------------


def t_cpu(measured: dict, bodies: float, workers: int) -> float:
    """Predicted seconds of MuJoCo C for a step of ``bodies`` bodies on ``workers`` processes."""
    return 0.0 if bodies <= 0 else measured["mujoco"]["s_per_body"] * max(bodies, workers) / workers


def t_gpu(measured: dict, gpu: str, bodies: float) -> float:
    """Predicted seconds of the GPU backend for a step of ``bodies`` bodies."""
    g = measured[gpu]
    return 0.0 if bodies <= 0 else g["a"] + g["b"] * bodies


def choose(measured: dict, gpu: str | None, batch: int, cpu_workers_alone: int, cpu_workers_hybrid: int,
           request: str) -> tuple[Decision, dict]:
    """The decision for steps of ``batch`` bodies, and the predicted seconds per step (a split
    only with MuJoCo Warp, the hybrid's GPU backend)."""
    alone = {"mujoco": t_cpu(measured, batch, cpu_workers_alone)}
    if gpu is None:
        return Decision("mujoco" if request == "auto" else "hybrid", None if request == "auto" else 0.0), {"predicted_s": alone}
    if gpu != "warp":
        alone[gpu] = t_gpu(measured, gpu, batch)
        return Decision(min(alone, key=alone.get)), {"predicted_s": alone}
    alone[gpu] = t_gpu(measured, gpu, batch)
    grid = np.round(np.linspace(0.0, 1.0, 101), 2)  # (a share of the bodies on average: `hybrid.gpu_count`)
    split = [max(t_gpu(measured, gpu, f * batch), t_cpu(measured, (1 - f) * batch, cpu_workers_hybrid)) for f in grid]
    best = int(np.argmin(split))
    faster = min(alone, key=alone.get)
    predicted = {"predicted_s": {**alone, "hybrid": split[best]}, "best_share": float(grid[best]),
                 "ideal_s": 1.0 / (1.0 / alone["mujoco"] + 1.0 / alone[gpu]) if alone["mujoco"] and alone[gpu] else 0.0}
    modelled = 0 < grid[best] < 1 and split[best] <= (1 - HYBRID_MARGIN) * alone[faster]
    timed = measured.get("split")
    if modelled and timed and timed.get("hybrid_s"):
        # The hybrid step as timed decides, against Warp alone as timed the same way and
        # MuJoCo C alone as predicted (throughput-bound: its model holds).
        shares = {float(k): v for k, v in timed["hybrid_s"].items()}
        share = min(shares, key=shares.get)
        alone = {"mujoco": alone["mujoco"], gpu: timed[f"{gpu}_s"]}
        faster = min(alone, key=alone.get)
        predicted["measured_s"] = {gpu: timed[f"{gpu}_s"], "hybrid": shares[share]}
        predicted["measured_share"] = share
        if shares[share] <= (1 - HYBRID_MARGIN) * alone[faster]:
            return Decision("hybrid", share), predicted
    elif modelled:  # figures without a timed hybrid step (given, not measured by `measure`)
        return Decision("hybrid", float(grid[best])), predicted
    if request == "hybrid":
        return Decision("hybrid", 1.0 if faster == gpu else 0.0), predicted
    return Decision(faster), predicted


def _summary(decision: Decision, predicted: dict, gpu: str | None, batch: int, cpu_workers_alone: int, cpu_workers_hybrid: int) -> str:
    """What was chosen and the figures it was chosen by, predicted and timed (one line)."""
    p = predicted["predicted_s"]
    figures = ", ".join(f"{k} {v:.2f}" for k, v in sorted(p.items(), key=lambda kv: kv[1]))
    m = predicted.get("measured_s")
    timed = f"; timed: the hybrid step {m['hybrid']:.2f} at share {predicted['measured_share']:g}, {gpu} alone {m[gpu]:.2f}" if m else ""
    if decision.backend == "hybrid" and decision.gpu_share not in (0.0, 1.0):
        what = (f"{decision.gpu_share:.0%} of each step's bodies on {gpu}, the rest on MuJoCo C ({cpu_workers_hybrid} workers), "
                f"both at once")
    elif decision.backend == "hybrid":
        what = f"gpu_share {decision.gpu_share:g}: every body on {gpu if decision.gpu_share else 'MuJoCo C'} (no split is {HYBRID_MARGIN:.0%} faster)"
    elif m:
        what = decision.backend + f" (no split is {HYBRID_MARGIN:.0%} faster)"
    else:
        what = decision.backend + ("" if gpu else " (no GPU backend to time here)")
    return (f"{what}; predicted s per step of {batch} bodies at the run's duration: {figures} (MuJoCo C alone on "
            f"{cpu_workers_alone} workers){timed}")


# ---- deciding for a run or study ----------------------------------------------------------------------


def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) and isinstance(data.get("entries"), list) else {"entries": []}
    except (OSError, ValueError):
        return {"entries": []}


def decide(request: str, sample_fn, *, gpu_share: float | None = None, stored: Decision | None = None,
           cache_dir: Path | None = None, workers: int | None = None, log=None) -> Decision:
    """The backend (and split) a run or study is simulated with: `settled` where no
    measurement is needed, else `calibrated` on ``sample_fn()`` (-> `Sample`: only then are
    the bodies made).  (`mjxevo.run.backends` calls the two itself, with its own sample.)"""
    return settled(request, gpu_share, stored) or calibrated(request, sample_fn(), cache_dir=cache_dir, workers=workers, log=log)


def _gpu_backend(request: str) -> str | None:
    accelerator = accelerator_present()
    return "warp" if warp_installed() else ("mjx" if accelerator and request == "auto" else None)


def settled(request: str, gpu_share: float | None = None, stored: Decision | None = None) -> Decision | None:
    """The decision where no measurement is needed, in this order: a named backend as asked;
    ``hybrid`` with a given ``gpu_share``; what the run's database already stores (``stored``:
    a resumed run keeps its split); ``auto`` without a GPU: MuJoCo C.  None: a calibration
    decides (`calibrated`)."""
    if request not in BACKENDS:
        raise ValueError(f"--backend {request!r}: allowed {', '.join(BACKENDS)}")
    if request not in ("auto", "hybrid"):
        return Decision(request)
    if request == "hybrid" and gpu_share is not None:
        return Decision("hybrid", float(gpu_share), f"gpu_share {gpu_share:g} as given")
    if stored is not None and (request == "auto" or stored.backend == "hybrid"):
        return Decision(stored.backend, stored.gpu_share, f"{_describe(stored)} as stored with the run (its database), not measured again")
    accelerator = accelerator_present()
    if request == "auto" and not accelerator:
        return Decision("mujoco", None, NO_GPU_REASON)
    if request == "hybrid" and _gpu_backend(request) != "warp":
        raise ValueError("--backend hybrid: its GPU share runs on MuJoCo Warp; pip install -e \".[warp]\"")
    return None


def calibrated(request: str, sample: Sample, *, cache_dir: Path | None = None, workers: int | None = None, log=None) -> Decision:
    """``auto`` or ``hybrid`` decided by timing this machine on ``sample`` (the run's own
    bodies): a calibration cached in ``cache_dir``, else a new one, cached there.  ``log``
    (default: stderr) gets the calibration's figures."""
    gpu = _gpu_backend(request)
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cores = len(os.sched_getaffinity(0))
    alone = workers or cores
    hybrid = hybrid_cpu_workers(workers)  # a core left for the GPU's host thread
    here = machine()
    key = sample.key(request, workers)
    path = None if cache_dir is None else Path(cache_dir) / CALIBRATION_FILE
    cache = _read(path) if path is not None else {"entries": []}
    for e in cache["entries"]:
        if e.get("machine_key") == machine_key(here) and e.get("key") == key and e.get("version", 1) == CALIBRATION_VERSION:
            d = e["decision"]
            return Decision(d["backend"], d.get("gpu_share"), f"{e['summary']}; this machine's calibration of {e['date']}, cached in {path}")
    t0 = time.perf_counter()
    log(f"calibrating --backend {request} for {sample.batch} bodies per step ({gpu or 'no GPU backend'} and MuJoCo C, "
        f"{CALIBRATION_DURATION:g}-s rollouts of the run's own bodies)")
    measured = measure(sample, gpu, hybrid, log=log, cpu_workers_alone=alone)
    killpoints.reached("calibration")  # measured, nothing cached or decided yet
    decision, predicted = choose(measured, gpu, sample.batch, alone, hybrid, request)
    seconds = time.perf_counter() - t0
    summary = _summary(decision, predicted, gpu, sample.batch, alone, hybrid)
    where = f"cached in {path}" if path is not None else "not cached"
    decision = dataclasses.replace(decision, reason=f"{summary}; calibrated in {seconds:.1f} s on this machine, {where}")
    if path is not None:
        cache["entries"].append({"version": CALIBRATION_VERSION, "machine": here, "machine_key": machine_key(here), "key": key, "request": request,
                                 "batch": sample.batch, "decision": {"backend": decision.backend, "gpu_share": decision.gpu_share},
                                 "summary": summary, "measured": measured, **predicted, "seconds": seconds,
                                 "date": time.strftime("%Y-%m-%d %H:%M:%S")})
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(cache, indent=1, default=float))
        tmp.replace(path)
    return decision


def _describe(d: Decision) -> str:
    return f"hybrid, gpu_share {d.gpu_share:g}" if d.backend == "hybrid" else d.backend


__all__ = ["CALIBRATION_FILE", "CALIBRATION_VERSION", "Decision", "Sample", "calibrated", "choose", "decide", "settled", "machine", "measure", "time_split"]
