#!/usr/bin/env bash
# One chunk of paper-scale training on a borrowed GPU, as ONE device command (issue #6, BUILD_NOTES
# "Chunked training"):
#
#   bash tools/gpu_chunk.sh HEAD SEEDS BUDGET_S [FIRST_SEED] [--set key=value ...]
#
# e.g. `bash tools/gpu_chunk.sh rp_dense 1 480` (head rp_dense, 1 seed, done training 480 s after the
# chunk started: the wheels, the unpack and the demo check come out of BUDGET_S, training gets the rest).
# Steps: install MuJoCo (carry/site.tar.xz if carried, else the wheels in .whl/) -> unpack carry/ckpt_<tag>/
# into the work directory if it is there -> collect (or find on disk) the demos and check them against the work directory's record (a fresh
# machine: ~80 s) -> `python -m tools.train_chunk --preset=paper --head=HEAD --set num_seeds=SEEDS --set
# seed=FIRST_SEED --set max_train_seconds=LEFT` with LEFT = what the steps before left of BUDGET_S -> pack
# the latest checkpoint into $OUT/ckpt_<tag>/ -> log to $OUT/<tag>.log. <tag> is HEAD, or HEAD_s<FIRST_SEED>
# when FIRST_SEED is not 0; the work directory is runs/table1_paper/<tag>. Training is hard-stopped (SIGINT)
# at LEFT + 60 s, and the pack runs anyway, so keep BUDGET_S <= ~540 for the 600 s command limit (pack and
# the final evaluation's overrun ~10-30 s). Until a run has an evaluation on record, the budget reserves
# EVAL_ESTIMATE_S (default 20 + 55 x SEEDS s: an H100's first evaluation with the SFP-Dense twin took 74 s
# for 1 seed and 131 s for 2, compile included) for it. Several runs in one call: tools/gpu_queue.sh.
#
# Bringing the checkpoint back for the next call (lead's machine, in the repo root):
#   once:        mkdir -p carry && echo /carry/ >> .git/info/exclude
#   after a call (the reply's files lie read-only under its files_at folder, F below), in one step:
#                python -m tools.chunk after --files=F --logs=results/logs/<job>
#                (verifies and copies every pack into carry/, records it, keeps the cache and the logs, and
#                prints the next call's carry list with its size); by hand, the same is:
#                rm -rf carry/ckpt_rp_dense && cp -r F/ckpt_rp_dense carry/ && chmod -R u+w carry/ckpt_rp_dense
#                python -m tools.chunk unpack --src=carry/ckpt_rp_dense --workdir=runs/table1_paper/rp_dense
#                (the last line is optional: a local copy to evaluate or inspect; `carry/` stays as it is)
#   next call:   the same command again, with carry ["carry/site.tar.xz", "carry/ckpt_rp_dense"]
#                (+ "carry/jax_cache.tar" once a call brought it back)
# Sizes: the working tree that travels must stay under 64 MiB. carry/site.tar.xz (5.6 MiB; made once with
# `python -m tools.site_pack --wheels=.whl --out=carry/site.tar.xz`) is the four wheels training needs
# (mujoco, mujoco-core, mujoco-mjx, trimesh: 17.8 MB in .whl/, which also works) pre-installed, less MJX's test
# models and MuJoCo's docs/headers/tests. A paper-scale seed's checkpoint packs to ~15.3 MiB, so three seeds
# (SEEDS=3, ~46 MiB) fit beside site.tar.xz, the repo (~2 MiB) and the compilation cache (~6 MiB); beside
# .whl/ only two do. What comes back from $OUT is at
# most 8 files: the pack may use 7 (parts of <= 15 MiB + manifest), the log is the 8th.
# The demos are collected (and fingerprinted) before training, in their own process: COLLECT_XLA_FLAGS=...
# applies to that process only. If they differ from the work directory's record the chunk stops, unless
# ON_MISMATCH=restart (the old work directory is moved aside and training starts from epoch 0); then
# RECOLLECT_XLA_FLAGS=... collects once more under those flags and prints how far the two collections are apart.
# Stop when the log's last line says "complete: True": then the final evaluation is in
# runs/table1_paper/<tag>/summary.json (also inside the pack). Record every returned pack in the repo
# (`python -m tools.chunk record --src=carry/ckpt_<tag> --dest=results/runs/table1_paper`, then
# commit): a run whose record says complete is not started again (RECORDS=... to look elsewhere).
# JAX's compilation cache comes back as $OUT/jax_cache.tar when it is <= CACHE_MAX_MIB (12) and a file is
# left of the 8: carry it as carry/jax_cache.tar and a fresh machine of the same card skips the compiles.

set -uo pipefail
if [ $# -lt 3 ]; then
  echo "usage: bash tools/gpu_chunk.sh HEAD SEEDS BUDGET_S [FIRST_SEED] [--set key=value ...]" >&2
  exit 2
fi
HEAD=$1 SEEDS=$2 BUDGET=$3
SEED=${4:-0}
shift $(( $# < 4 ? $# : 4 ))
TAG=$HEAD
[ "$SEED" != 0 ] && TAG=${HEAD}_s${SEED}
PRESET=${PRESET:-paper}  # PRESET, PY and NO_WHEELS=1: for a local smoke test only (e.g. PRESET=test)
PY=${PY:-python3}
WORKDIR=${WORKROOT:-runs/table1_$PRESET}/$TAG
OUTROOT=${OUT:-out}
mkdir -p "$OUTROOT"
LOG=${CHUNK_LOG:-$OUTROOT/$TAG.log}  # CHUNK_LOG: append to this file instead (tools/gpu_queue.sh)

. "$(dirname "$0")/mujoco_site.sh"

chunk() {
  local tstart=$SECONDS
  echo "== gpu_chunk preset=$PRESET $HEAD seeds=$SEEDS first_seed=$SEED budget=${BUDGET}s tag=$TAG workdir=$WORKDIR commit=${DENSE6D_COMMIT:-unknown} $(date -u +%FT%TZ)"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
  if [ -n "${NO_WHEELS:-}" ]; then
    export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
  else
    install_mujoco || exit 1  # tools/mujoco_site.sh
  fi
  export PYTHONUNBUFFERED=1
  # XLA's compiled executables persist in an ignored folder: a second chunk on the same warm machine
  # (whose ignored data/ and runs/ also stay) then skips the epoch and evaluation compiles.
  export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
  # A Pallas kernel is embedded as Triton IR with source locations, which the cache key keeps: without this,
  # any edit that moves lines in a kernel's file (sim/_pallas*.py, models/_fused_mlp.py) makes the next fresh
  # machine recompile the rollout / epoch / evaluation (BUILD_NOTES, Reproduction). No locations, same keys.
  export JAX_TRACEBACK_IN_LOCATIONS_LIMIT=${JAX_TRACEBACK_IN_LOCATIONS_LIMIT:-0}
  # ... and a fresh machine starts from the cache an earlier call brought back (carry/jax_cache.tar).
  if [ -f carry/jax_cache.tar ]; then
    "$PY" -m tools.chunk cache-load --src=carry/jax_cache.tar --cache="$JAX_COMPILATION_CACHE_DIR" || true
  fi
  local rec=${RECORDS:-results/runs/table1_$PRESET}/$TAG/pack.manifest.json
  # The epochs this call trains to: the last `epochs=E` among the --set options, else the run's own (a
  # milestone run, `--set epochs=100`, is complete at 100 and resumed to 200 with `--set epochs=200`).
  local want=0 a
  for a in "$@"; do [[ "$a" =~ ^epochs=([0-9]+)$ ]] && want=${BASH_REMATCH[1]}; done
  if [ ! -d "carry/ckpt_$TAG" ] && [ -f "$rec" ] && python3 -c 'import json,sys; m = json.load(open(sys.argv[1])); sys.exit(0 if m.get("complete") and m["epoch"] >= int(sys.argv[2]) else 1)' "$rec" "$want"; then
    echo "== $TAG is complete (recorded in $rec): nothing to train; not restarting it from scratch"
    exit 0
  fi
  local m; m=$(ls carry/ckpt_$TAG/*.manifest.json 2>/dev/null | head -1)
  if [ -n "$m" ] && python3 -c 'import json,sys; m = json.load(open(sys.argv[1])); sys.exit(0 if m.get("complete") and m["epoch"] >= int(sys.argv[2]) else 1)' "$m" "$want"; then
    echo "== $TAG: the carried pack is complete (epoch >= ${want/#0/its own}): nothing to train"
    exit 0
  fi
  if [ ! -d "carry/ckpt_$TAG" ] && [ -f "$rec" ] && [ -z "${FROM_SCRATCH:-}" ] && [ ! -d "$WORKDIR/checkpoints" ]; then
    echo "== $TAG is recorded at epoch $(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["epoch"])' "$rec") in $rec, but carry/ckpt_$TAG is absent: carry its pack (FROM_SCRATCH=1 starts it over)"
    exit 1
  fi
  if [ -d "carry/ckpt_$TAG" ] && [ -f "$rec" ] && [ -z "${FROM_SCRATCH:-}" ]; then
    python3 - "carry/ckpt_$TAG" "$rec" <<'EOF' || exit 1
import json, pathlib, sys
packs = sorted(pathlib.Path(sys.argv[1]).glob("*.manifest.json"))
have = json.loads(packs[0].read_text())["epoch"] if packs else -1
want = json.loads(pathlib.Path(sys.argv[2]).read_text())["epoch"]
if have < want:
  sys.exit(f"== {sys.argv[1]} holds epoch {have}, but {sys.argv[2]} records epoch {want}: carry the newer pack")
EOF
  fi
  if [ -d "carry/ckpt_$TAG" ]; then
    "$PY" -m tools.chunk unpack --src="carry/ckpt_$TAG" --workdir="$WORKDIR" || exit 1
  else
    echo "no carry/ckpt_$TAG: starting $WORKDIR from scratch"
  fi
  # The demos are re-collected on each machine: collect them here (a separate process, so that
  # COLLECT_XLA_FLAGS touch only the collection) and check them against the work directory's record.
  local trainargs=(--preset="$PRESET" --head="$HEAD" --workdir="$WORKDIR" --set num_seeds="$SEEDS" --set seed="$SEED")
  local t1=$SECONDS
  xflags() { local f="$*"; f="${f#"${f%%[! ]*}"}"; echo "${f%"${f##*[! ]}"}"; }  # trimmed: XLA reads " " as a file name
  XLA_FLAGS=$(xflags "${COLLECT_XLA_FLAGS:-}" "${XLA_FLAGS:-}") "$PY" -m tools.train_chunk "${trainargs[@]}" "$@" --check_dataset
  local crc=$?
  echo "== dataset check exit status $crc after $(( SECONDS - t1 ))s (COLLECT_XLA_FLAGS='${COLLECT_XLA_FLAGS:-}')"
  if [ $crc = 3 ] && [ "${ON_MISMATCH:-stop}" = restart ]; then
    local stamp; stamp=$(date -u +%Y%m%dT%H%M%S)
    echo "== ON_MISMATCH=restart: $WORKDIR -> $WORKDIR.mismatch_$stamp; training starts from epoch 0 on this machine's demos"
    mv "$WORKDIR" "$WORKDIR.mismatch_$stamp" || exit 1
    if [ -n "${RECOLLECT_XLA_FLAGS:-}" ]; then
      # Collect again under other flags (e.g. deterministic ops), keeping the first collection aside
      # to print how far the two are apart; later chunks must then pass COLLECT_XLA_FLAGS the same.
      local ds; ds=$(sed -n 's/^DATASET_CHECK .*"path": "\([^"]*\)".*/\1/p' "$LOG" | tail -1)
      mv "$ds" "$ds.first_$stamp" || exit 1
      t1=$SECONDS
      XLA_FLAGS=$(xflags "$RECOLLECT_XLA_FLAGS" "${XLA_FLAGS:-}") "$PY" -m tools.train_chunk "${trainargs[@]}" "$@" \
          --check_dataset --compare_to="$ds.first_$stamp"
      echo "== re-collection under XLA_FLAGS='$RECOLLECT_XLA_FLAGS': exit status $? after $(( SECONDS - t1 ))s"
    fi
  elif [ $crc != 0 ]; then
    echo "== the dataset check failed (exit $crc): not training (ON_MISMATCH=restart starts the run afresh)"
    exit $crc
  fi
  local t0=$SECONDS
  local left=$(( ${BUDGET%.*} - (SECONDS - tstart) ))  # what the wheels, unpack and demo check left of BUDGET_S
  local rc=0
  if [ "$left" -lt 60 ]; then
    echo "== only ${left}s of the ${BUDGET}s budget left after the demo check: not training"
  else
    echo "== training with max_train_seconds=$left (of BUDGET_S=$BUDGET)"
    timeout --signal=INT --kill-after=20 $(( left + 60 )) "$PY" -m tools.train_chunk --preset="$PRESET" --head="$HEAD" \
        --workdir="$WORKDIR" --set num_seeds="$SEEDS" --set seed="$SEED" --set max_train_seconds="$left" \
        --eval_estimate_s="${EVAL_ESTIMATE_S:-$(( 20 + 55 * SEEDS ))}" "$@"
    rc=$?
  fi
  echo "== tools.train_chunk exit status $rc after $(( SECONDS - t0 ))s"
  "$PY" -m tools.chunk pack --workdir="$WORKDIR" --out="$OUTROOT/ckpt_$TAG" --name="$TAG" --max_files=7 || exit 1
  "$PY" - "$WORKDIR" "$OUTROOT/ckpt_$TAG" <<'EOF'
import json, pathlib, sys
w, o = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
s = json.loads((w / "summary.json").read_text()) if (w / "summary.json").is_file() else {}
m = json.loads(next(o.glob("*.manifest.json")).read_text())
mib = m["bytes"] / 2**20
site = pathlib.Path("carry/site.tar.xz")  # the MuJoCo that travels: site.tar.xz if carried, else .whl/
mj, mj_name = ((site.stat().st_size, site.name) if site.is_file() else
               (sum(p.stat().st_size for p in pathlib.Path(".whl").glob("*.whl")), ".whl"))
mj /= 2**20
print(f"== chunk result: epoch {m['epoch']}/{s.get('epochs', '?')} | complete: {s.get('complete')} | pack "
      f"{mib:.1f} MiB in {len(m['parts'])} part(s) -> bring {o.name}/ back into carry/ for the next call")
if mib + mj + 4 > 64:
  print(f"WARNING: this pack ({mib:.1f} MiB) + {mj_name} ({mj:.1f} MiB) + the repo exceed the 64 MiB working "
        "tree a call can carry: train fewer seeds per work directory")
EOF
  if [ -z "${IN_QUEUE:-}" ]; then save_cache; fi  # gpu_queue.sh saves it once, after its runs
  return $rc
}

save_cache() {  # the compilation cache into $OUT, when a file is left of the 8 and it is small enough
  if [ "$(find "$OUTROOT" -type f | wc -l)" -lt 8 ]; then
    "${PY:-python3}" -m tools.chunk cache-save --cache="${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}" \
        --out="$OUTROOT/jax_cache.tar" --max_mib="${CACHE_MAX_MIB:-12}" || true
  else
    echo "== the compilation cache is not saved: \$OUT holds 8 files already"
  fi
}

chunk "$@" 2>&1 | tee -a "$LOG"
