#!/usr/bin/env bash
# One device call: the trajectory optimiser (experiments.optimize_pour, issue #28 item 4) on the quick env's
# validation configurations, randomised smoothing (--direction=smoothed: forward rollouts only, so the GPU's
# batch carries the 2 x num_samples + 1 rollouts of every sequence), as far as the call's time goes.
#   device run:  [PARTS="..."] bash tools/gpu_optimize.sh [TOTAL_S]      (carry: carry/site.tar.xz or .whl)
# Parts, in the order given, each with its own timeout and the optimiser's run-time budget (what is left of
# TOTAL_S, default 560); records under $OUT/<part>/ (record.md, record.json, actions.npz):
#   demo     from the demonstrator's actions, smoothing the real performance, lr 0.001 / 0.003 / 0.01
#   tilt     from "tilt in place", smoothing the surrogate, lr 0.003 / 0.01 / 0.03
# Settings (env): NUM_CONFIGS (8), ITERS (40), SAMPLES (8 antithetic pairs), SIGMA (0.05), KNOTS (10), REPLICAS
# (0; > 0: --replicas, the jittered copies every iterate is also measured on), JITTER (1e-4 m), SCHEDULE (constant
# or cosine); tilt's step sizes TILT_LR (0.003,0.01,0.03), demo's DEMO_LR (0.001,0.003,0.01); tilt's own
# TILT_SIGMA, TILT_SAMPLES (default: SIGMA, SAMPLES; the last of a repeated flag wins); PART_S
# (280): the most seconds one part takes (its compile included; the optimiser stops PART_S - 150 s into its run).
set -u
TOTAL=${1:-560}
. "$(dirname "$0")/gpu_common.sh"
left() { echo $(( TOTAL - SECONDS - 20 )); }
common="--num_configs=${NUM_CONFIGS:-8} --iterations=${ITERS:-40} --direction=smoothed --num_samples=${SAMPLES:-8}
  --sigma=${SIGMA:-0.05} --knots=${KNOTS:-10} --replicas=${REPLICAS:-0} --jitter=${JITTER:-1e-4}
  --schedule=${SCHEDULE:-constant}"
run_part() {  # run_part NAME ARGS...
  local name=$1; shift
  local t; t=$(left); [ "$t" -gt "${PART_S:-280}" ] && t=${PART_S:-280}
  if [ "$t" -lt 200 ]; then echo "[$name] skipped: ${t}s left"; return; fi
  part "$name" "$t" python -m experiments.optimize_pour $common --max_seconds=$(( t - 150 )) --out="$OUT/$name" "$@"
  grep -h "^\[demo\|^\[tilt\|iterations, compile\|error" "$OUT/$name.log" | cut -c1-220 | tail -8
}
for p in ${PARTS:-demo tilt}; do
  case $p in
    demo) run_part demo --starts=demonstrator --smoothed_objective=performance --learning_rate=${DEMO_LR:-0.001,0.003,0.01} ;;
    tilt) run_part tilt --starts=tilt --smoothed_objective=surrogate --learning_rate=${TILT_LR:-0.003,0.01,0.03} \
            ${TILT_SIGMA:+--sigma=$TILT_SIGMA} ${TILT_SAMPLES:+--num_samples=$TILT_SAMPLES} ;;
    *) echo "unknown part $p" ;;
  esac
done
tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log gpu.txt 2>/dev/null) && (cd "$OUT" && rm -f *.log gpu.txt)
