# Sourced by the one-call GPU scripts (gpu_suite.sh, gpu_sim_sweep.sh, gpu_kernels.sh): sets OUT (default
# ./gpu_out), installs the carried MuJoCo wheels from .whl/ into .site/ (unless NO_WHEELS is set), records
# the card and jax version in $OUT/gpu.txt, and defines `part NAME TIMEOUT_S CMD...`, which runs CMD with its
# own timeout, logs it to $OUT/NAME.log and prints its exit status and seconds.
OUT=${OUT:-./gpu_out}; mkdir -p "$OUT"; OUT=$(cd "$OUT" && pwd)
export PYTHONUNBUFFERED=1
if [ -z "${NO_WHEELS:-}" ] && ls .whl/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$PWD/.site" .whl/*.whl || exit 1
  export PYTHONPATH="$PWD/.site:$PWD"
fi
nvidia-smi -L > "$OUT/gpu.txt" 2>&1; python -c "import jax; print(jax.__version__, jax.devices())" >> "$OUT/gpu.txt" 2>&1
part() {  # part NAME TIMEOUT_S CMD...
  local name=$1 t=$2; shift 2
  local t0=$SECONDS
  timeout "$t" "$@" > "$OUT/$name.log" 2>&1
  echo "[$name] rc=$? ${SECONDS}s total, part $((SECONDS - t0))s"
}
