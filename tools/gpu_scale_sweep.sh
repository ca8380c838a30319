#!/usr/bin/env bash
# The scale sweep (experiments.scale_sweep) on a GPU, across the calls of one warm machine.
#   device run:  DENSE6D_COMMIT=<short HEAD> bash tools/gpu_scale_sweep.sh [WAIT_S [SWEEP FLAGS...]]
#   (carry: carry/site.tar.xz or .whl)
# The first call copies the tree to /tmp/scale_sweep/code (a later call re-sends the tree; the running sweep keeps
# its own copy), installs MuJoCo there and starts the sweep under setsid with its work directories in
# /tmp/scale_sweep/runs and a persistent compilation cache; every call (the first included) then waits up to
# WAIT_S seconds (default 540) or until the sweep ends, prints its progress and packs every finished or running
# run's config.json, metrics.jsonl, summary.json and dataset.json, with the sweep's log, into $OUT/sweep.tgz.
# Later calls on the same warm machine only wait and pack. SWEEP FLAGS go to experiments.scale_sweep (first call).
set -u
WAIT=${1:-540}; shift || true
OUT=${OUT:-./gpu_out}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
R=/tmp/scale_sweep
if [ ! -f "$R/pid" ]; then
  mkdir -p "$R/code" "$R/runs"
  tar --exclude=./.whl --exclude=./.git -cf - . | tar -xf - -C "$R/code"
  cd "$R/code"
  . tools/gpu_common.sh
  export JAX_COMPILATION_CACHE_DIR=$R/jax_cache
  setsid nohup python -m experiments.scale_sweep --root="$R/runs" "$@" > "$R/sweep.log" 2>&1 < /dev/null &
  echo $! > "$R/pid"
  echo "== started the sweep (pid $(cat "$R/pid")): python -m experiments.scale_sweep --root=$R/runs $*"
  cat "$OUT/gpu.txt"
fi
end=$((SECONDS + WAIT))
while [ $SECONDS -lt $end ] && kill -0 "$(cat "$R/pid")" 2>/dev/null; do sleep 5; done
kill -0 "$(cat "$R/pid")" 2>/dev/null && echo "== the sweep is running" || echo "== the sweep has ended"
grep -h "^== \|error\|Error\|success\|compiled\|collected" "$R/sweep.log" | cut -c1-220 | tail -40
tail -3 "$R/sweep.log" | cut -c1-220
(cd "$R" && find runs \( -name summary.json -o -name metrics.jsonl -o -name config.json -o -name dataset.json \) \
   -print0 | tar czf "$OUT/sweep.tgz" --null -T - sweep.log) 2>/dev/null
ls -la "$OUT"
