#!/usr/bin/env bash
# One device call (written in session 7, issues #3 and #6): where an evaluation's time goes, and the Pallas
# farthest-point-sampling kernel against the XLA loop, on the same card.
# Parts, each with its own timeout (T1..T3, seconds):
#   fps        python -m experiments.check_fps_gpu: (a) which rounding order XLA's squared distances use on
#              this card and which kernel order reproduces its indices, (b) XLA loop vs kernel for B = 25 /
#              64 / 160 clouds (2000 -> 1000 and 1000 -> 250), (c) the kernel's variant sweep, (d)
#              precompute_indices_batched on 160 clouds with each impl (fraction of equal index arrays)
#   eval_xla   python -m experiments.bench_eval (paper preset, rp_dense, C = 25, 100 steps): the Evaluator's
#              rollout in cumulative stages (reset, sim, +observe, +indices, policy) and the split loss
#   eval_fps   the same for the stages that run FPS, with backbone_overrides.fps_impl=pallas: the
#              evaluation's time with the kernel (the same networks; indices equal or differing only at
#              near-ties, see (a)/(d))
#   device run:  bash benchmarks/gpu_eval.sh     (carry: ["carry/site.tar.xz"]; results in $OUT: the JSONs,
#                logs.tgz)
set -u
. "$(dirname "$0")/_gpu_common.sh"
part fps ${T1:-150} python -m experiments.check_fps_gpu --out="$OUT/fps_gpu.json"
part eval_xla ${T2:-270} python -m experiments.bench_eval --repeats=2 --out="$OUT/bench_eval_xla.json"
part eval_fps ${T3:-150} python -m experiments.bench_eval --repeats=2 --split_samples=0 \
  --stages=reset,sim+observe+indices,policy --set 'backbone_overrides.fps_impl=pallas' \
  --out="$OUT/bench_eval_fps.json"
grep -h "^|\|device\|error\|Error" "$OUT"/fps.log "$OUT"/eval_xla.log "$OUT"/eval_fps.log 2>/dev/null | cut -c1-200 | head -120
pack_out "$OUT/none"
ls -la "$OUT"
