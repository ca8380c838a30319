#!/usr/bin/env bash
# One lease, several device calls: a queue of jobs started once in the background (setsid, it outlives each call
# on a warm machine) and polled by every call after it. Results live under /tmp/lease (outside the copied tree);
# each poll packs what has finished, logs included and checkpoints excluded, into $OUT/lease.tgz (torch_cluster's
# wheel, once built, inside it: carry it in .srcpkg/ next time and no build runs).
#   device run:  DENSE6D_COMMIT=<sha> bash tools/gpu_lease.sh start [POLL_S]   (carry: carry/site.tar.xz, .srcpkg)
#                bash tools/gpu_lease.sh poll [POLL_S]       (the next call, within the machine's idle window)
# The poll after the queue has finished also returns the compilation cache as $OUT/jax_cache.tar (<= CACHE_MAX_MIB,
# default 12; `python -m tools.chunk after` keeps it in carry/): carried to the next lease's start, on the same
# card and code its compiles are loaded instead.
# POLL_S (default 560): how long the call waits for the queue before it packs and returns. Each pack is returned
# by the first poll that finds it finished (save every call's files: `python -m tools.chunk after` for each).
# The queue (QUEUE, default "together timed"):
#   together  at once, the GPU shared (results, not speeds): tools/gpu_quick_table.sh PARTS=main (Table I at the
#             quick scale, 3 seeds a head), benchmarks.robustness (10,000 random-action episodes),
#             benchmarks.numerics_check at the paper preset (5,000 updates, 3 seeds, fused against unfused), and
#             torch_cluster's build on the CPU cores; each JAX process takes a fixed share of the card's memory
#   timed     after `together`, one at a time (speeds): PARTS="sim torch eval grad" tools/gpu_figures.sh
#   paper     Table I at the paper's scale to its next milestone (T1_EPOCHS, default 100), one network after
#             another (T1_HEADS, default "rp_dense flow"; tools/gpu_chunk.sh, work directories in /tmp/t1, packs
#             in out/packs, handed back as $OUT/ckpt_<tag>/; T1_SETS: further --set options, e.g. "--set
#             fps_chunk=1"; "auto": tools/fps_pick.py's choice from an earlier timed fpschunk part), each given what
#             is left until T1_END_S after the queue's start (default 1230); beside it, the card shared:
#             benchmarks.robustness (10,000 episodes; RB_PARTS=build leaves it out), the scale sweep's SWEEP_POINTS
#             for SWEEP_HEADS (experiments.scale_sweep; SWEEP_POINTS=none: not run) and torch_cluster's build; then, the card quiet and if the
#             time allows, the FINAL_PARTS of tools/gpu_figures.sh (default: torch). A network whose dataset check
#             finds other demos than its record (exit 3) ends the list: the rest would train on those demos.
# The queue runs from a copy of the tree in /tmp/lease/code: a later call's re-sent tree leaves it alone.
set -u
MODE=${1:-poll}; POLL=${2:-560}
L=/tmp/lease; mkdir -p "$L/out"
OUT=${OUT:-./gpu_out}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1
if [ "$MODE" = start ] && [ ! -f "$L/started" ]; then
  touch "$L/started"
  # MuJoCo outside the tree: each call re-sends the tree, which removes an untracked .site/ there.
  mkdir -p "$L/site" && tar -xJf carry/site.tar.xz -C "$L/site" || { echo "[lease] no carry/site.tar.xz"; exit 1; }
  export PYTHONPATH="$L/site:$PWD"
  python3 -c "import mujoco.mjx" 2>/dev/null || { echo "[lease] import mujoco.mjx fails"; exit 1; }
  mkdir -p "$L/code" && tar --exclude=./.git --exclude=./.whl -cf - . | tar -xf - -C "$L/code"
  # The compilation cache an earlier lease brought back (carry/jax_cache.tar): the demo rollout, the epochs and
  # the evaluations of the same code on the same card are loaded, not compiled (minutes of each lease).
  [ -f carry/jax_cache.tar ] && python3 -m tools.chunk cache-load --src=carry/jax_cache.tar --cache="$L/jc"
  export PYTHONPATH="$L/site:$L/code"
  cat > "$L/queue.sh" <<EOF
set -u; cd "$L/code"; T0=\$(date +%s); export PYTHONPATH="$PYTHONPATH" PYTHONUNBUFFERED=1 DENSE6D_COMMIT="${DENSE6D_COMMIT:-}" NO_WHEELS=1
# One persistent compilation cache for the jobs that do not name their own (the paper runs, the timed trainer
# table), without source locations in its keys (tools/gpu_chunk.sh says why); brought back by the last poll.
export JAX_COMPILATION_CACHE_DIR=$L/jc JAX_TRACEBACK_IN_LOCATIONS_LIMIT=0
for q in ${QUEUE:-together timed}; do
  case \$q in
    together)
      (OUT=$L/out/qt XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 PARTS=main bash tools/gpu_quick_table.sh ${T_QT:-1300} \
         > $L/qt.log 2>&1; echo "qt rc=\$?" >> $L/done) &
      (OUT=$L/out/rb XLA_PYTHON_CLIENT_MEM_FRACTION=0.25 PARTS="build robust" T_ROBUST=${T_ROBUST:-1200} \
         TC_NICE=10 bash tools/gpu_figures.sh > $L/rb.log 2>&1; echo "rb rc=\$?" >> $L/done) &
      (mkdir -p $L/out/nc; XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout ${T_NC:-1300} python -m benchmarks.numerics_check \
         --out=$L/out/nc --workdir=/tmp/nc_work > $L/out/nc/run.log 2>&1; echo "nc rc=\$?" >> $L/done) &
      wait ;;
    paper)
      END=\$((T0 + \${T1_END_S:-1230}))
      SETS="\${T1_SETS:-}"; [ "\$SETS" = auto ] && SETS="\$(python3 -m tools.fps_pick $L/out/tm)"
      echo "t1 sets: '\$SETS'" >> $L/done
      (for h in \${T1_HEADS:-rp_dense flow}; do
         left=\$((END - \$(date +%s)))
         [ \$left -lt \${T1_MIN_S:-300} ] && { echo "t1 \$h: \${left}s left: not started" >> $L/done; break; }
         OUT=$L/out/packs WORKROOT=/tmp/t1 IN_QUEUE=1 EVAL_ESTIMATE_S=${T1_EVAL_S:-200} JAX_COMPILATION_CACHE_DIR=$L/jc XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 \
           bash tools/gpu_chunk.sh \$h 1 \$left 0 --set epochs=\${T1_EPOCHS:-100} --set eval_every=\${T1_EPOCHS:-100} \$SETS \
           > $L/t1_\$h.log 2>&1; rc=\$?; echo "t1 \$h rc=\$rc" >> $L/done
         # 3: this machine's demos differ from the run's record; networks trained on them would not share a table
         [ \$rc = 3 ] && { echo "t1: dataset mismatch at \$h: the rest not started" >> $L/done; break; }
       done) &
      (OUT=$L/out/rb XLA_PYTHON_CLIENT_PREALLOCATE=false PARTS="\${RB_PARTS:-build robust}" T_ROBUST=\${T_ROBUST:-700} \
         TC_NICE=10 bash tools/gpu_figures.sh > $L/rb.log 2>&1; echo "rb rc=\$?" >> $L/done) &
      [ "\${SWEEP_POINTS:-}" = none ] && echo "sw skipped" >> $L/done || (mkdir -p $L/out/sw; XLA_PYTHON_CLIENT_PREALLOCATE=false JAX_COMPILATION_CACHE_DIR=$L/jc_sw timeout \${T_SW:-1000} \
         python -m experiments.scale_sweep --root=/tmp/sweep --points=\${SWEEP_POINTS:-n512@16000,medium@16000} --heads=\${SWEEP_HEADS:-flow,rp_dense} \
         > $L/out/sw/sweep.log 2>&1; echo "sw rc=\$?" >> $L/done;
       (cd /tmp && find sweep \( -name summary.json -o -name metrics.jsonl -o -name config.json -o -name dataset.json \) \
         -print0 | tar czf $L/out/sw/sweep_runs.tgz --null -T -)) &
      wait
      left=\$((T0 + \${QUEUE_END_S:-1330} - \$(date +%s)))
      if [ \$left -gt 200 ]; then
        OUT=$L/out/fin PARTS="\${FINAL_PARTS:-torch}" bash tools/gpu_figures.sh > $L/fin.log 2>&1; echo "fin rc=\$?" >> $L/done
      else echo "final parts skipped (\${left}s left)" >> $L/done; fi ;;
    timed)
      OUT=$L/out/tm PARTS="\${TIMED_PARTS:-sim torch eval grad}" T_EVAL=300 T_GRAD=300 bash tools/gpu_figures.sh \
        > $L/tm.log 2>&1; echo "tm rc=\$?" >> $L/done ;;
  esac
done
echo "queue finished" >> $L/done
EOF
  setsid nohup bash "$L/queue.sh" > "$L/queue.log" 2>&1 < /dev/null &
  echo "[lease] queue started: ${QUEUE:-together timed}"
fi
t0=$SECONDS
while [ $((SECONDS - t0)) -lt "$POLL" ] && ! grep -q "queue finished" "$L/done" 2>/dev/null; do sleep 10; done
echo "[lease] after $((SECONDS - t0)) s: $(tr '\n' ' ' < "$L/done" 2>/dev/null)"
for f in "$L"/qt.log "$L"/rb.log "$L"/tm.log "$L"/fin.log "$L"/out/nc/run.log "$L"/t1_*.log "$L"/out/sw/sweep.log; do
  [ -f "$f" ] && { echo "== $f"; grep -av "^I1\|^W1\|Warning\|warn(" "$f" | cut -c1-180 | tail -${TAIL:-8}; }
done
ls /tmp/quick_table/main/*/ 2>/dev/null | head -20
(cd "$L" && tar czf "$OUT/lease.tgz" --exclude='checkpoints' --exclude='packs' *.log done out 2>/dev/null)
# Whole packs, each once: a pack an earlier poll returned (its .sent newer than its manifest) is not sent again,
# so the compilation cache below finds room among the 8 files a call returns (FRESH_PACKS=0: send them all).
for d in "$L"/out/packs/ckpt_*; do
  ls "$d"/*.manifest.json > /dev/null 2>&1 || continue
  if [ "${FRESH_PACKS:-1}" = 1 ] && [ "$d/.sent" -nt "$(ls "$d"/*.manifest.json | head -1)" ]; then
    echo "[lease] $(basename "$d"): returned by an earlier poll, not sent again"; continue
  fi
  mkdir -p "$OUT/$(basename "$d")" && cp "$d"/*.manifest.json "$d"/*.part* "$OUT/$(basename "$d")/" && touch "$d/.sent"
done
# Once the queue is done, the compilation cache, where a file is left of the 8 a call returns: carry it next time.
if grep -q "queue finished" "$L/done" 2>/dev/null && [ "$(find "$OUT" -type f | wc -l)" -lt 8 ]; then
  python3 -m tools.chunk cache-save --cache="$L/jc" --out="$OUT/jax_cache.tar" --max_mib="${CACHE_MAX_MIB:-12}" || true
fi
[ -d /tmp/quick_table ] && (cd /tmp && find quick_table -path '*/res/*' -type f -size -4M -print0 2>/dev/null | tar czf "$OUT/qt_res.tgz" --null -T - 2>/dev/null)
ls -la "$OUT"
