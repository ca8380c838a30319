#!/usr/bin/env bash
# One device call (session 4): the trainer at paper scale on a GPU (issue #6's planning figures), the
# backbone step's per-kernel profile (issue #3), and the 1024 x 864 simulator row on the final code (#2).
# Parts, each with its own timeout:
#   prof      bench_backbone --fused --profile with XLA's command buffers off, so the trace names each
#             kernel (with them on, one CUDA graph hides them all); its updates/s is not the headline figure
#   sim1024   bench_sim at 1024 envs x 864 particles, kernels=auto (Pallas), pair_chunk=16 default
#   chunk1    experiments/gpu_chunk.sh rp_dense, 1 seed, a short budget: demo collection at paper scale,
#             epoch compile, updates/s inside the trainer, one evaluation of 25 episodes (eval_every=3);
#             its checkpoint pack comes back (the first chunk of rp_dense seed 0)
#   train3    3 seeds vmapped in one job, no evaluation (the dataset chunk1 collected is reused)
#   device run:  bash benchmarks/gpu_probe.sh     (carry: .whl)
set -u
. "$(dirname "$0")/_gpu_common.sh"
XLA_FLAGS="--xla_gpu_enable_command_buffer=" part prof ${T1:-60} python -m experiments.bench_backbone \
  --modes precomputed --out_dims 3 --repeats 2 --fused --profile "$OUT/prof" --profile_top 60
part sim1024 ${T2:-80} python -m experiments.bench_sim --preset=gpu --dims=6 --batches=1024 --searches=grid \
  --settle_steps=40 --loop_envs=0 --repeats=2 --nobreakdown
part chunk1 ${T3:-240} bash experiments/gpu_chunk.sh rp_dense 1 ${B3:-180} 0 --set eval_every=3 --set log_every=1
part train3 ${T4:-170} timeout --signal=INT --kill-after=10 ${T4:-160} python -m experiments.train --preset=paper \
  --head=rp_dense --workdir=runs/probe3 --set num_seeds=3 --set max_train_seconds=${B4:-120} \
  --set eval_every=0 --set log_every=1
cp "$OUT"/prof/plugins/profile/*/*perfetto_trace.json.gz "$OUT/bb_trace.json.gz" 2>/dev/null
mv "$OUT/prof/step_hlo.txt.gz" "$OUT/bb_step_hlo.txt.gz" 2>/dev/null
rm -rf "$OUT/prof"
grep -h "env-steps/s\|updates/s\|compiled\|collected\|eval\|chunk result\|^| [0-9]" "$OUT"/*.log 2>/dev/null \
  | cut -c1-190 | head -90
tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log gpu.txt) && (cd "$OUT" && rm -f *.log gpu.txt)
ls -la "$OUT" "$OUT"/ckpt_* 2>/dev/null
