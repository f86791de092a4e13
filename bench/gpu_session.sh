#!/usr/bin/env bash
# One device call: every GPU measurement of this project, each step time-boxed, results in $OUT.
#   bash bench/gpu_session.sh sim|learn|runs|study|prepare|ridge|hybrid|stages|mjxderive ...   (steps to run, in order)
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH} XLA_PYTHON_CLIENT_PREALLOCATE=false WARP_CACHE_PATH=/tmp/warp-cache
log() { echo "== $(date +%H:%M:%S) $*" | tee -a "$OUT/log.txt"; }
run_timing() {  # per-generation wall time and evaluations/s of every run under $1
  python3 - "$1" "$2" <<'PY'
import json, sqlite3, sys, pathlib
rows = []
for db in sorted(pathlib.Path(sys.argv[1]).glob("*/run.sqlite")):
    c = sqlite3.connect(db)
    for g, wall, eps, comp in c.execute("SELECT generation, wall_s, evals_per_s, compiles FROM timing ORDER BY generation"):
        rows.append(dict(run=db.parent.name, generation=g, wall_s=wall, evals_per_s=eps, compiles=comp))
pathlib.Path(sys.argv[2]).write_text(json.dumps(rows, indent=1))
for r in rows:
    print(r)
PY
}
for step in "$@"; do
  case $step in
    install)  # warp-lang (carried in parts to /tmp/parts, WARP_WHEEL its name) + the small wheels (.whl/*.whl, or copied
      # to /tmp/parts by an earlier call of the same warm machine) -> /tmp/site
      log install
      if [ ! -d /tmp/site/warp ]; then
        w=/tmp/${WARP_WHEEL:-warp_lang-1.20.0-py3-none-manylinux_2_28_x86_64.whl}
        cat /tmp/parts/part* > $w && sha256sum $w | cut -c1-16 | tee -a "$OUT/log.txt"
        python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site $w $(ls .whl/*.whl 2>/dev/null || ls /tmp/parts/*.whl) 2>&1 | tail -3
      fi
      [ -f .wcache/warp-cache.tgz ] && [ ! -d /tmp/warp-cache ] && tar xzf .wcache/warp-cache.tgz -C /tmp
      python3 -c "import warp, mujoco, mujoco.mjx; print('warp', warp.__version__, 'mujoco', mujoco.__version__)" 2>&1 | tail -1 | tee -a "$OUT/log.txt" ;;
    install-c)  # MuJoCo C only (no warp-lang): .whl/*.whl -> /tmp/site, for the steps that use no GPU (ridge)
      log install-c
      [ -d /tmp/site/mujoco ] || python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl 2>&1 | tail -3
      python3 -c "import mujoco; print('mujoco', mujoco.__version__)" 2>&1 | tail -1 | tee -a "$OUT/log.txt" ;;
    mjxderive)  # issue 19: MJX's derivation on the device equals the compiler's (float32), and what it costs per batch
      log mjxderive; timeout ${MJXDERIVE_BOX:-150} python3 bench/check_mjx_derive.py --out "$OUT/mjx_derive.json" 2>&1 | tee -a "$OUT/log.txt" ;;
    warpcheck) log warpcheck; timeout ${CHECK_BOX:-200} python3 bench/check_warp.py --kernel-cache /tmp/warp-cache --out "$OUT/check_warp.json" 2>&1 | tee -a "$OUT/log.txt" ;;
    stages)  # issue 19 item 4: where a padded step goes (per-stage CUDA events, raw / padded-same / padded-mixed / tight-mixed, 900 worlds)
      log "stages ${STAGES_ARGS:-}"; timeout ${STAGES_BOX:-240} python3 bench/bench_warp_stages.py --kernel-cache /tmp/warp-cache --out "$OUT/warp_stages.json" ${STAGES_ARGS:-} 2>&1 | tee -a "$OUT/log.txt" ;;
    backends) log "backends $BACKENDS_ARGS"; timeout ${BACKENDS_BOX:-480} python3 bench/bench_backends.py --kernel-cache /tmp/warp-cache --out "$OUT/backends.json" $BACKENDS_ARGS 2>&1 | tee -a "$OUT/log.txt" ;;
    stream)  # STREAM_ARGS="--duration 30": rollouts at the study's own length (1-s ones scaled by 30 read +30 % on an H200, 2026-12-22)
      log "stream ${STREAM_BACKENDS:-warp,mujoco}"; timeout ${STREAM_BOX:-420} python3 bench/bench_stream.py --backends ${STREAM_BACKENDS:-warp,mujoco} --workers 16 ${STREAM_ARGS:-} --out "$OUT/stream.json" 2>&1 | tee -a "$OUT/log.txt" ;;
    hybrid)  # issue 20: hybrid (MuJoCo Warp + C at once) vs each alone at 900/150/10/50 hills bodies (bench_hybrid: the 1.1x-ideal
      # and never-slower goals), then paper.toml projected on hybrid and on Warp alone (bench_stream: the 25 % goal); ~7.7 min
      log "hybrid ${HYBRID_BATCHES:-900,150,10,50}"
      timeout ${HYBRID_BOX:-170} python3 bench/bench_hybrid.py --batches ${HYBRID_BATCHES:-900,150,10,50} --env hills --shares ${HYBRID_SHARES:-0.5} --out "$OUT/hybrid.json" 2>&1 | grep -v -i "^module \|^warp " | tee -a "$OUT/log.txt"
      log "hybrid stream ${HYBRID_STREAM_BACKENDS:-hybrid,warp}"
      timeout ${HYBRID_STREAM_BOX:-290} python3 bench/bench_stream.py --backends ${HYBRID_STREAM_BACKENDS:-hybrid,warp} ${STREAM_ARGS:-} --out "$OUT/stream-hybrid.json" 2>&1 | grep -v -i "^module \|^warp " | tee -a "$OUT/log.txt" ;;
    presets)  # issue 14: what each candidate preset costs on MuJoCo Warp (PRESETS, comma-separated), one process
      log "presets $PRESETS"; timeout ${PRESET_BOX:-240} python3 bench/bench_preset_cost.py --backends warp --presets $PRESETS --batches ${PRESET_BATCHES:-900,4096} --envs hills --duration 1 --repeats 2 --time-budget $((${PRESET_BOX:-240} - 40)) --out "$OUT/preset-cost.json" 2>&1 | grep -v -i "^module \|^warp " | tee -a "$OUT/log.txt" ;;
    slice)  # issue 11: a measured slice of the paper's study on one backend (SLICE_BACKEND, SLICE_S seconds)
      log "study slice ${SLICE_BACKEND:-warp} ${SLICE_S:-300} s"; rm -rf /tmp/slice
      # SLICE_DET: its gpu_determinism (default: the study's); SLICE_PYSPY=1: py-spy samples it (--nonblocking) and
      # bench/pyspy_summary.py summarises; every MuJoCo Warp program the study builds gets a line (bench/trace_programs.py).
      (echo "backend = \"${SLICE_BACKEND:-warp}\""; [ -n "${SLICE_DET:-}" ] && echo "gpu_determinism = \"$SLICE_DET\""; cat experiments/paper.toml) > /tmp/paper-slice.toml
      spy=(); [ -n "${SLICE_PYSPY:-}" ] && spy=(/tmp/site/bin/py-spy record -r 20 -f raw --nonblocking -d $((${SLICE_S:-300} - 5)) -o "$OUT/slice-pyspy-raw.txt" --)
      timeout ${SLICE_S:-300} "${spy[@]}" python3 bench/trace_programs.py -m mjxevo.study ${SLICE_STUDY:-/tmp/paper-slice.toml} --out /tmp/slice 2>&1 | tr '\r' '\n' | grep -v -i "^warp\|^module " > "$OUT/slice-log.txt"
      [ -f "$OUT/slice-pyspy-raw.txt" ] && python3 bench/pyspy_summary.py "$OUT/slice-pyspy-raw.txt" --top 30 --out "$OUT/slice-pyspy.json" > "$OUT/slice-pyspy.txt" 2>&1
      grep "^\[program\]" "$OUT/slice-log.txt" | tee -a "$OUT/log.txt"
      tail -25 "$OUT/slice-log.txt" | tee -a "$OUT/log.txt"
      python3 bench/slice_summary.py /tmp/slice --seconds ${SLICE_S:-300} --log "$OUT/slice-log.txt" --out "$OUT/slice.json" 2>&1 | tee -a "$OUT/log.txt" ;;
    prepare)  # issue 19: host work of the warp backend per new body and per template growth (one process, one core)
      log prepare; timeout ${PREPARE_BOX:-300} python3 bench/bench_prepare.py --backends ${PREPARE_BACKENDS:-warp} ${PREPARE_ARGS:-} --out "$OUT/prepare.json" 2>&1 | grep -v -i "^warp\|^module " | tee -a "$OUT/log.txt" ;;
    classes)  # issue 29 item 3: one template vs per-terrain vs template classes side by side (own streams), 30-s rollouts, + raw-median
      for w in ${CLASSES_WORLDS:-900}; do
        log "classes $w worlds ${CLASSES_ARGS:-}"
        timeout ${CLASSES_BOX:-300} python3 bench/bench_classes.py --worlds $w --rollout --sequential --kernel-cache /tmp/warp-cache ${CLASSES_ARGS:-} --out "$OUT/classes-$w${CLASSES_TAG:-}.json" 2>&1 | grep -v -i "^warp\|^module " | tee -a "$OUT/log.txt"
      done ;;
    step)  # issue 29 item 1: where a steady 900-body step of the study goes (bench/paper-steady.toml), + replay + raw; STEP_ARGS (--own-flat, --ticks N, --study,
      # --iterations K: the Newton loop capped, step and raw alike; bench_iteration_cap.py screens a cap on evolved gaits)
      log "step ${STEP_ARGS:-}"; timeout ${STEP_BOX:-300} python3 bench/bench_gpu_step.py --kernel-cache /tmp/warp-cache ${STEP_ARGS:-} --out "$OUT/step${STEP_TAG:-}.json" 2>&1 | grep -v -i "^warp\|^module " | tee -a "$OUT/log.txt" ;;
    profile)  # issue 29 item 3: which kernels the template's step goes to, against the raw body with distinct controllers and the
      # largest body (CUPTI, launches issued one by one: inside replayed graphs CUPTI sees no kernels); PROFILE_ARGS="--schemes one,terrain"
      log "profile ${PROFILE_ARGS:-}"; timeout ${PROFILE_BOX:-240} python3 bench/bench_kernel_profile.py --kernel-cache /tmp/warp-cache ${PROFILE_ARGS:-} --out "$OUT/kernel-profile.json" 2>&1 | grep -v -i "^warp\|^module " | tee -a "$OUT/log.txt" ;;
    cache) tar czf "$OUT/warp-cache.tgz" -C /tmp warp-cache && ls -la "$OUT/warp-cache.tgz" ;;
    sim) log sim; timeout 330 python3 bench/bench_sim.py --batches 1,1024,8192,32768 --envs flat,hills --duration 1 --distinct 256 --cpu-workers 16 --time-budget 290 --out "$OUT/sim.json" 2>&1 | grep -v -i warp | tee -a "$OUT/log.txt" ;;
    sim2) log sim2; timeout 540 python3 bench/bench_sim.py --batches 1,1024,8192,32768 --envs flat,hills --duration 1 --distinct 256 --cpu-workers 16 --cpu-evals 256 --cpu-duration 30 --time-budget 480 --out "$OUT/sim2.json" 2>&1 | grep -v -i warp | tee -a "$OUT/log.txt" ;;
    run5|run1)  # issue 4: hills, budget 30, 5 seeds or 1; RUN_DURATION (s of sim, 30), RUN_GENS (2), RUN_BOX (s, 420)
      seeds=$([ $step = run5 ] && echo 0-4 || echo 0)
      dur=${RUN_DURATION:-30}; gens=${RUN_GENS:-2}
      log "run hills B30 ${dur}-s seeds $seeds generations $gens"
      rm -rf /tmp/$step
      timeout ${RUN_BOX:-420} python3 -m mjxevo.run --backend mjx --env hills --budget 30 --seeds $seeds --generations $gens --duration $dur --population 10 --offspring 10 --out /tmp/$step 2>&1 | grep -v -i warp | tr '\r' '\n' | tail -8 | tee -a "$OUT/log.txt"
      run_timing /tmp/$step "$OUT/$step-${dur}s.json" | tee -a "$OUT/log.txt" ;;
    latency) log latency; timeout 420 python3 bench/bench_latency.py --batches ${LAT_BATCHES:-10,150} --envs ${LAT_ENVS:-hills} --variants ${LAT_VARIANTS:-default,graphs,graphs_unroll} --timeout 140 --out "$OUT/latency.json" 2>&1 | grep -v -i warp | tee -a "$OUT/log.txt" ;;
    lbatch)  # the stream's BO chunks stepped in one vmapped call against one call each: time, and equal bit for bit?
      log "learner batching ${LBATCH_ARGS:-}"; timeout ${LBATCH_BOX:-200} python3 bench/bench_learner_batching.py ${LBATCH_ARGS:-} --out "$OUT/learner-batching.json" 2>&1 | tail -12 | tee -a "$OUT/log.txt" ;;
    learn) log "learn ${LEARN_ARGS:-}"; timeout ${LEARN_BOX:-150} python3 bench/bench_learn.py ${LEARN_ARGS:-} --out "$OUT/learn.json" 2>&1 | tail -12 | tee -a "$OUT/log.txt" ;;
    resume9)  # issue 29: the smoke study on backend = "warp", uninterrupted, and killed with -9 mid-study then --resume'd: the
      # databases must be the same (bench/compare_databases.py)
      # RESUME_DET: the studies' gpu_determinism (default: the study's)
      # (a top-level key: written beside the backend line, before any table)
      sed "s/^backend = \"mujoco\"/backend = \"warp\"${RESUME_DET:+\\ngpu_determinism = \"$RESUME_DET\"}/" experiments/smoke.toml > /tmp/smoke-warp.toml
      if [ ! -d /tmp/r9-whole ]; then  # (the twice step leaves one)
        log "resume9: uninterrupted"; timeout ${RESUME_BOX:-280} python3 -m mjxevo.study /tmp/smoke-warp.toml --out /tmp/r9-whole --quiet 2>&1 | tail -3 | tee -a "$OUT/log.txt"
      fi
      # Killed once RESUME_KILL_ROWS (2) generations are committed across its databases (the kernels are cached by then,
      # so a fixed delay could outlast the whole study), and the count at the kill is logged (it must be short of the whole).
      log "resume9: killed after ${RESUME_KILL_ROWS:-2} committed generations"; python3 -m mjxevo.study /tmp/smoke-warp.toml --out /tmp/r9-killed --quiet > /tmp/r9.log 2>&1 &
      r9=$!; python3 - ${RESUME_KILL_ROWS:-2} $r9 <<'PY' | tee -a "$OUT/log.txt"
import os, pathlib, signal, sqlite3, sys, time
want, pid, t0 = int(sys.argv[1]), int(sys.argv[2]), time.time()
def committed():
    n = 0
    for db in pathlib.Path("/tmp/r9-killed").rglob("run.sqlite"):  # study/<env-budget>/<run>/run.sqlite
        try:
            n += sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.1).execute("SELECT COUNT(*) FROM timing").fetchone()[0]
        except sqlite3.Error:
            pass
    return n
while committed() < want and time.time() - t0 < 280 and os.path.exists(f"/proc/{pid}"):
    time.sleep(0.05)
n, alive = committed(), os.path.exists(f"/proc/{pid}")
os.kill(pid, signal.SIGKILL)
print(f"killed -9 at {time.time() - t0:.1f} s with {n} generations committed" + ("" if alive else ": NOT mid-study, it had ended"))
PY
      wait $r9 2>/dev/null; rm -rf /tmp/r9-atkill; cp -r /tmp/r9-killed /tmp/r9-atkill
      log "resume9: resumed"; timeout ${RESUME_BOX:-280} python3 -m mjxevo.study /tmp/smoke-warp.toml --out /tmp/r9-killed --resume --quiet 2>&1 | tail -3 | tee -a "$OUT/log.txt"
      # What the killed study had committed, kept bit for bit by its resume (the check that holds on a GPU, where MuJoCo
      # Warp is not run-to-run deterministic), then the whole against the uninterrupted study, and (RESUME_TWICE=1) a
      # second uninterrupted study against the first: the run-to-run difference on the card, which a resume cannot beat.
      python3 bench/compare_databases.py --kept /tmp/r9-atkill /tmp/r9-killed 2>&1 | tail -4 | tee -a "$OUT/log.txt" "$OUT/resume9.txt"
      python3 bench/compare_databases.py /tmp/r9-whole /tmp/r9-killed 2>&1 | tee -a "$OUT/resume9.txt" | tail -1 | tee -a "$OUT/log.txt"
      if [ -n "${RESUME_TWICE:-}" ]; then
        timeout ${RESUME_BOX:-280} python3 -m mjxevo.study /tmp/smoke-warp.toml --out /tmp/r9-whole2 --quiet > /dev/null 2>&1
        python3 bench/compare_databases.py /tmp/r9-whole /tmp/r9-whole2 2>&1 | tail -1 | sed 's/^/twice uninterrupted: /' | tee -a "$OUT/log.txt" "$OUT/resume9.txt"
      fi ;;
    twice)  # the smoke study on backend = "warp" twice, uninterrupted: are the databases equal (RESUME_DET: gpu_determinism)?
      sed "s/^backend = \"mujoco\"/backend = \"warp\"${RESUME_DET:+\\ngpu_determinism = \"$RESUME_DET\"}/" experiments/smoke.toml > /tmp/smoke-warp.toml
      for k in 1 2; do log "twice: run $k"; timeout ${RESUME_BOX:-280} python3 -m mjxevo.study /tmp/smoke-warp.toml --out /tmp/r9-whole$k --quiet > /dev/null 2>&1; done
      rm -rf /tmp/r9-whole; cp -r /tmp/r9-whole1 /tmp/r9-whole  # resume9's uninterrupted study, if it follows
      python3 bench/compare_databases.py /tmp/r9-whole1 /tmp/r9-whole2 2>&1 | tee "$OUT/twice.txt" | tail -1 | sed 's/^/twice uninterrupted: /' | tee -a "$OUT/log.txt" ;;
    runs)
      for seeds in 0-4 0; do
        log "run hills B30 seeds $seeds"
        timeout 200 python3 -m mjxevo.run --backend mjx --env hills --budget 30 --seeds $seeds --generations 2 --population 10 --offspring 10 --out /tmp/runs-$seeds 2>&1 | grep -v -i warp | tail -6 | tee -a "$OUT/log.txt"
      done
      mkdir -p /tmp/allruns && cp -r /tmp/runs-0-4 /tmp/allruns/seeds5 2>/dev/null; cp -r /tmp/runs-0 /tmp/allruns/seeds1 2>/dev/null
      run_timing /tmp/runs-0-4 "$OUT/run5.json" | tee -a "$OUT/log.txt"; run_timing /tmp/runs-0 "$OUT/run1.json" | tee -a "$OUT/log.txt" ;;
    study)
      log "study group: hills B30, 3 controllers x 5 seeds (batch 150)"
      timeout 240 python3 -m mjxevo.run --backend mjx --env hills --budget 30 --seeds 0-4 --controllers 1,4,8 --generations 1 --population 10 --offspring 10 --out /tmp/study15 2>&1 | grep -v -i warp | tail -4 | tee -a "$OUT/log.txt"
      run_timing /tmp/study15 "$OUT/study15.json" | tail -3 | tee -a "$OUT/log.txt" ;;
    ridge)  # issue 21: evolved-gait fidelity on hills whose first crest is RIDGE_FIRST (0.45) m ahead, MuJoCo C only (no GPU).
      # One bench process per preset of RIDGE_PRESETS (default euler,fast), side by side, each its seeds RIDGE_SEEDS (1-5) in
      # one lockstep group; `reference` (RIDGE_REF_SEEDS, 1-2) one process per seed (its steps wait for its slowest body);
      # RIDGE_WORKERS MuJoCo C processes each (default: the cores / the processes, at least 4).  RIDGE_BOX (s, 540): the
      # bench is killed at RIDGE_BOX, its cost phase skipped after RIDGE_BOX - 60 s.  RIDGE_HEIGHT: the ridges this high
      # (m) instead of the paper's 0.35 (the authors' run simulated 0.1225).  RIDGE_ARGS: more bench flags (a local screen:
      # "--budget 3 --population 4 --offspring 2 --generations 1").  Each process writes $OUT/ridge-<preset>[-s<seed>][-h<H>].json
      # after its group (and its log next to it); join the files of every call with
      #   python bench/bench_evolved_fidelity.py --merge ridge-*.json --out bench/ridge-fidelity.json
      seeds_of() { echo $1 | tr ',' '\n' | while IFS=- read a b; do seq $a ${b:-$a}; done; }
      # RIDGE_SPLIT=1: every preset one process per seed too (RIDGE_WORKERS each; reference RIDGE_REF_WORKERS).
      jobs_=(); for p in $(echo ${RIDGE_PRESETS:-euler,fast} | tr ',' ' '); do
        if [ $p = reference ]; then for s in $(seeds_of ${RIDGE_REF_SEEDS:-1-2}); do jobs_+=("reference:$s:-s$s"); done
        elif [ -n "${RIDGE_SPLIT:-}" ]; then for s in $(seeds_of ${RIDGE_SEEDS:-1-5}); do jobs_+=("$p:$s:-s$s"); done
        else jobs_+=("$p:${RIDGE_SEEDS:-1-5}:"); fi
      done
      # RIDGE_OUT: where the JSON goes (default $OUT); a folder that outlives the call (on a warm machine) lets the
      # next call skip what is done (its runs' evolutions are reused from /tmp/ridge either way); copied to $OUT.
      ro=${RIDGE_OUT:-$OUT}; mkdir -p "$ro"
      box=${RIDGE_BOX:-540}; n=${#jobs_[@]}; w=${RIDGE_WORKERS:-$(( $(nproc) / n > 4 ? $(nproc) / n : 4 ))}; h=${RIDGE_HEIGHT:+-h$RIDGE_HEIGHT}
      log "ridge: ${jobs_[*]} (preset:seeds), first crest ${RIDGE_FIRST:-0.45} m${RIDGE_HEIGHT:+, $RIDGE_HEIGHT m high}, $n processes x $w workers (reference ${RIDGE_REF_WORKERS:-$w}), box $box s"
      for job in "${jobs_[@]}"; do
        IFS=: read p seeds tag <<< "$job"
        jw=$w; [ $p = reference ] && jw=${RIDGE_REF_WORKERS:-$w}
        timeout $box python3 bench/bench_evolved_fidelity.py --envs hills --first-ridge ${RIDGE_FIRST:-0.45} ${RIDGE_HEIGHT:+--hill-height $RIDGE_HEIGHT} \
          --presets $p --seeds $seeds --group-seeds --workers $jw --cost-bodies ${RIDGE_COST_BODIES:-8} --time-budget $((box - 60)) \
          --work /tmp/ridge ${RIDGE_ARGS:-} --out "$ro/ridge-$p$tag$h.json" >> "$ro/ridge-$p$tag$h.log" 2>&1 &
      done
      wait; [ "$ro" != "$OUT" ] && cp "$ro"/ridge-* "$OUT"/ 2>/dev/null
      for f in "$OUT"/ridge-*.log; do echo "-- $f"; grep -v "^|" "$f" | tail -n 4; done | tee -a "$OUT/log.txt" ;;
    fidelity) log fidelity; timeout 200 python3 bench/bench_fidelity.py --pairs 200 --workers 16 --presets fast --no-reference --mjx --out "$OUT/fidelity-mjx.json" 2>&1 | grep -v -i warp | tee -a "$OUT/log.txt" ;;
  esac
done
log done
