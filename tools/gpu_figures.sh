#!/usr/bin/env bash
# The GPU figures of issues #29 (item 2), #27 and #28 on the current code, as two device calls on one warm
# machine (the second started as soon as the first returns). Each part has its own timeout and prints
# rc=<status>; the logs come back as logs.tgz, the JSONs beside it.
#   device run:  PARTS="build robust sim camera" bash tools/gpu_figures.sh     (carry: carry/site.tar.xz, .srcpkg)
#                PARTS="train torch grad" bash tools/gpu_figures.sh           (same carry)
#                PARTS="trainer" bash tools/gpu_figures.sh                    (same carry: .srcpkg's built wheel)
# Parts:
#   build   starts tools/build_torch_cluster.sh (torch_cluster, ToolFlowNet's fps / radius / knn CUDA ops, from
#           the carried sdist .srcpkg/torch_cluster-*.tar.gz, its 9 ops compiled in parallel) in the background
#           (setsid: it outlives this call on a warm machine); log in /tmp/tc/build.log
#   robust  benchmarks.robustness: 10,000 episodes of random bounded actions, default env (4000 slots)
#   sim     benchmarks.bench_sim at 25 and 1024 envs x 864 particles, twice with one persistent compilation cache
#           (/tmp/jc_sim): the first compiles cold and fills it, the second reads it (compile times both)
#   rowcap  benchmarks.bench_sim at 1024 envs x 864 particles with the neighbour search's row_capacity 36, then 48
#   camera  benchmarks.camera at 25 and 1024 envs, 128^2 pixels (render table + share of a policy step)
#   train   experiments.train --preset=paper (rp_dense): 1, 2 and 3 vmapped seeds, each stopped on a time budget
#           after a few epochs (updates/s per epoch and the epoch's compile from the log), then 1 seed again
#           with the persistent compilation cache the first filled (/tmp/jc_train)
#   fpschunk  the same trainer, 1 seed, with the FPS indices computed inside each update (fps_chunk=1) and for
#           25 updates at once (fps_chunk=25; and 3 seeds), then fps_chunk=1 again: updates/s side by side
#   torch   benchmarks.torch_pointnet2 with torch_cluster if the build finished (waits up to TC_WAIT s for it),
#           graphs recomputed every step (ToolFlowNet's way) and precomputed; plain-PyTorch ops alongside
#   trainer benchmarks.bench_trainer at the paper preset (rp_dense): the trainer at 1 seed with fps_chunk=1, and at
#           fps_chunk=25 with 1 and 3 seeds, each on a time budget (the first B_FIRST s, as it collects the demos on a
#           fresh machine; then B_TRAINER s), beside its FLOP count and the card's peak, the PyTorch rows of part torch
#           (the same torch_cluster wheel) and the numerics check's H100 verdict: $OUT/bench_trainer.md and .json;
#           BT_RUNS and BT_TORCH narrow the rows (its --runs and --torch)
#   eval    benchmarks.bench_eval --stages=evaluator: the trainer's whole final evaluation at the paper preset
#           (split losses over 10,000 + 1,000 samples, 25 validation + 25 held-out rollouts by RP-Dense and its
#           SFP-Dense twin), per part, first call (compiles) apart from the warm ones
#   profile the paper preset's backbone update (benchmarks.bench_backbone --fused --fps_impl=auto, out_dim 6; fused SA1,
#           the Pallas FPS) traced by jax.profiler, once with FPS, ball query and kNN inside every update (--modes=inside,
#           the preset's redraw, one FPS launch per update) and once with the indices precomputed, each summarised by
#           module and kernel ($OUT/profile_<mode>.md) and set against benchmarks.roofline's floors for the card
#           ($OUT/roofline_<mode>.md). PROFILE_ARGS replaces the sizes (default: the preset's batch 16, N = 2000)
#   grad    benchmarks.grad_horizon's memory table at the paper preset's env (full size), float32, one env, over
#           100 policy steps (its compile took > 120 s at T = 1: give it T_GRAD >= 300)
set -u
. "$(dirname "$0")/gpu_common.sh"
PARTS=${PARTS:-build robust sim camera}
has() { [[ " $PARTS " == *" $1 "* ]]; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> "$OUT/gpu.txt" 2>&1
if has build; then
  mkdir -p /tmp/tc
  if ls .srcpkg/torch_cluster-*.whl >/dev/null 2>&1; then
    echo "[build] a built wheel is carried: no build"
  elif [ ! -f /tmp/tc/started ]; then
    touch /tmp/tc/started
    setsid nohup nice -n ${TC_NICE:-0} bash tools/build_torch_cluster.sh $(ls .srcpkg/torch_cluster-*.tar.gz | head -1) \
      /tmp/tc/wheel ${TC_JOBS:-9} > /tmp/tc/build.log 2>&1 < /dev/null &
    echo "[build] started in the background"
  else
    echo "[build] already started on this machine"
  fi
fi
if has robust; then
  part robust ${T_ROBUST:-300} python -m benchmarks.robustness --out="$OUT/robustness.json"
  tail -12 "$OUT/robust.log"
fi
if has sim; then
  for pass in cold cached; do
    JAX_COMPILATION_CACHE_DIR=/tmp/jc_sim part sim_$pass ${T_SIM:-90} python -m benchmarks.bench_sim --preset=gpu \
      --dims=6 --batches=25,1024 --searches=grid --settle_steps=40 --loop_envs=0 --repeats=3 --nobreakdown \
      --out="$OUT/sim_$pass.json"
    grep -h "compile\|env-steps/s\|^|" "$OUT/sim_$pass.log" | cut -c1-170 | tail -8
  done
fi
if has rowcap; then  # the neighbour search's row capacity, 36 (the old default) against 48, one after the other
  for rc in 36 48; do
    part sim_row$rc ${T_SIM:-120} python -m benchmarks.bench_sim --preset=gpu --dims=6 --batches=1024 --searches=grid \
      --settle_steps=40 --loop_envs=0 --repeats=3 --nobreakdown --env=row_capacity=$rc --out="$OUT/sim_row$rc.json"
    grep -h "^|" "$OUT/sim_row$rc.log" | cut -c1-170 | tail -2
  done
fi
if has camera; then
  part camera ${T_CAMERA:-100} python -m benchmarks.camera --envs=25,1024 --resolutions=128 --repeats=10 \
    --out="$OUT/camera.json"
  grep -h "^|" "$OUT/camera.log" | cut -c1-200
fi
W=/tmp/train_figs
tr() {  # tr NAME SEEDS BUDGET_S [--set KEY=VALUE ...]
  local name=$1 seeds=$2 budget=$3; shift 3
  JAX_COMPILATION_CACHE_DIR=/tmp/jc_train part $name $(( budget + 60 )) python -m experiments.train --preset=paper \
    --head=rp_dense --workdir=$W/$name --set num_seeds=$seeds --set max_train_seconds=$budget "$@"
  grep -h "data:\|collected\|compiled\|updates/s\|stopped" "$OUT/$name.log" | cut -c1-170 | tail -8
}
if has fpschunk; then  # FPS indices inside each update against 25 updates' at once (fps_chunk), side by side
  tr fps_chunk1_s1 1 ${B_CHUNK1:-180}  # the first also collects the demos
  tr fps_chunk25_s1 1 ${B_CHUNK:-100} --set fps_chunk=25
  tr fps_chunk25_s3 3 ${B_CHUNK:-100} --set fps_chunk=25
  tr fps_chunk1_s1_again 1 ${B_CHUNK:-100}
fi
if has train; then
  tr train_s1 1 ${B_TRAIN1:-200}
  tr train_s2 2 ${B_TRAIN:-90}
  tr train_s3 3 ${B_TRAIN:-90}
  tr train_s1_cached 1 ${B_TRAIN_CACHED:-45}
fi
tc_site() {  # tc_site PART: waits up to TC_WAIT s for part build's wheel, installs it in /tmp/tc/site; TCW: the wheel
  local waited=0
  while [ -f /tmp/tc/started ] && ! grep -q "build rc=" /tmp/tc/build.log 2>/dev/null && [ $waited -lt ${TC_WAIT:-120} ]; do
    sleep 5; waited=$((waited + 5))
  done
  echo "[$1] build: $(tail -1 /tmp/tc/build.log 2>/dev/null) (waited ${waited}s)"
  cp /tmp/tc/build.log "$OUT/tc_build.log" 2>/dev/null
  TCW=$(ls /tmp/tc/wheel/torch_cluster-*.whl .srcpkg/torch_cluster-*.whl 2>/dev/null | head -1)
  [ -n "$TCW" ] && cp "$TCW" "$OUT/"  # carry it next time (.srcpkg/): no second build
  [ -n "$TCW" ] && [ ! -d /tmp/tc/site/torch_cluster ] \
    && python3 -m pip install -q --no-deps --no-index --target /tmp/tc/site "$TCW"
}
if has torch; then
  tc_site torch
  if [ -n "$TCW" ]; then
    PYTHONPATH="/tmp/tc/site:$PYTHONPATH" part torch_tc_inside 80 python -m benchmarks.torch_pointnet2 --tf32 \
      --ops=torch_cluster --out_dims 3 --out="$OUT/torch_tc_inside.json"
    PYTHONPATH="/tmp/tc/site:$PYTHONPATH" part torch_tc_pre 60 python -m benchmarks.torch_pointnet2 --tf32 \
      --ops=torch_cluster --precompute --out_dims 3 --out="$OUT/torch_tc_pre.json"
  fi
  part torch_plain_pre 60 python -m benchmarks.torch_pointnet2 --tf32 --ops=plain-torch --precompute --out_dims 3 \
    --out="$OUT/torch_plain_pre.json"
  grep -h "updates/s\|backend\|^|" "$OUT"/torch_*.log 2>/dev/null | cut -c1-170
fi
if has trainer; then
  tc_site trainer
  PYTHONPATH="/tmp/tc/site${PYTHONPATH:+:$PYTHONPATH}" part trainer ${T_TRAINER:-560} python -m benchmarks.bench_trainer \
    --preset=paper --head=rp_dense --runs=${BT_RUNS:-s1_chunk1,s1_chunk25,s3_chunk25} --first_budget_s=${B_FIRST:-240} \
    --budget_s=${B_TRAINER:-60} --margin_s=60 --torch=${BT_TORCH:-recomputed,precomputed,plain} --torch_timeout_s=90 \
    --numerics=results/bench/numerics/h100_paper/numerics_check.json --out="$OUT"
  grep -h "^|\|^- " "$OUT/bench_trainer.md" 2>/dev/null | cut -c1-240
fi
if has eval; then
  part eval ${T_EVAL:-420} python -m benchmarks.bench_eval --stages=evaluator --repeats=2 --out="$OUT/evaluator.json"
  grep -h "^|\|evaluator\]" "$OUT/eval.log" | cut -c1-170 | tail -12
fi
if has profile; then
  card=h100; grep -qi "H200" "$OUT/gpu.txt" 2>/dev/null && card=h200
  for mode in inside precomputed; do
    part profile_$mode ${T_PROFILE:-240} python -m benchmarks.bench_backbone --fused --fps_impl=auto --modes=$mode \
      --out_dims=6 --repeats=3 ${PROFILE_ARGS:-} --profile=/tmp/profile_$mode --out="$OUT/profile_$mode.json"
    # The summary bench_backbone printed: from its "--profile '<device>': ... ms of events per update" line on.
    awk '/^--profile .*ms of events per update/{p=1} /^--profile: trace/{p=0} p' "$OUT/profile_$mode.log" \
      > "$OUT/profile_$mode.md"
    rm -rf /tmp/profile_$mode
    part roofline_$mode 60 python -m benchmarks.roofline --card=$card --out_dim=6 --profile="$OUT/profile_$mode.md" \
      "--measured_on=$(grep -m1 "^NVIDIA" "$OUT/gpu.txt" | cut -d, -f1 || true) ${DENSE6D_COMMIT:+at commit $DENSE6D_COMMIT,} $(date -u +%F), indices $mode" \
      ${ROOFLINE_ARGS:-} --out="$OUT/roofline_$mode.md"
    grep -h "^| \*\*total\|^\*\*Update roofline" "$OUT/roofline_$mode.md" 2>/dev/null | cut -c1-240
  done
fi
if has grad; then
  part grad ${T_GRAD:-300} python -m benchmarks.grad_horizon --preset=paper --horizons=100 --modes=walls \
    --directions=1 --float64=false --out="$OUT/grad_memory.json"
  grep -h "^|\|MiB" "$OUT/grad.log" | cut -c1-170 | tail -12
fi
tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log gpu.txt 2>/dev/null) && (cd "$OUT" && rm -f *.log gpu.txt)
ls -la "$OUT"
