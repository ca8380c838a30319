# Sourced by the one-call GPU scripts (gpu_suite.sh, gpu_sim_sweep.sh, gpu_kernels.sh): sets OUT (default
# ./gpu_out), installs MuJoCo into .site/ from carry/site.tar.xz or else the wheels in .whl/ (unless NO_WHEELS
# is set), records the card and jax version in $OUT/gpu.txt, and defines `part NAME TIMEOUT_S CMD...`, which runs CMD with its
# own timeout, logs it to $OUT/NAME.log and prints its exit status and seconds, and `pack_out PROFDIR`, which
# leaves at most a few files in $OUT (what comes back is at most 8): the logs in logs.tgz, and a
# bench_backbone --profile trace and HLO from PROFDIR as bb_trace.json.gz / bb_step_hlo.txt.gz.
OUT=${OUT:-./gpu_out}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1
# The device's copy of .git can lag the tree that was sent: the sender names its commit (experiments.cli.git_commit
# reads DENSE6D_COMMIT), e.g. `DENSE6D_COMMIT=<git rev-parse --short HEAD, run here> PARTS=... bash tools/...`.
[ -n "${DENSE6D_COMMIT:-}" ] || echo "DENSE6D_COMMIT unset: records name the copied .git's HEAD, $(git rev-parse --short HEAD 2>/dev/null)"
. "$(dirname "${BASH_SOURCE[0]}")/mujoco_site.sh"
if [ -z "${NO_WHEELS:-}" ] && { [ -f carry/site.tar.xz ] || ls .whl/*.whl >/dev/null 2>&1; }; then
  install_mujoco || exit 1
fi
nvidia-smi -L > "$OUT/gpu.txt" 2>&1; python -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
part() {  # part NAME TIMEOUT_S CMD...
  local name=$1 t=$2; shift 2
  local t0=$SECONDS
  timeout "$t" "$@" > "$OUT/$name.log" 2>&1
  echo "[$name] rc=$? ${SECONDS}s total, part $((SECONDS - t0))s"
}
pack_out() {  # pack_out PROFDIR
  cp "$1"/plugins/profile/*/*perfetto_trace.json.gz "$OUT/bb_trace.json.gz" 2>/dev/null
  mv "$1/step_hlo.txt.gz" "$OUT/bb_step_hlo.txt.gz" 2>/dev/null
  rm -rf "$1"
  tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log gpu.txt) && (cd "$OUT" && rm -f *.log gpu.txt)
}
