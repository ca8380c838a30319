#!/usr/bin/env bash
# Builds a torch_cluster wheel (ToolFlowNet's fps / radius / knn CUDA ops) on a GPU machine from its sdist:
#   bash tools/build_torch_cluster.sh SDIST WHEEL_DIR [JOBS]
# torch_cluster's setup.py compiles without ninja (MAX_JOBS does nothing) and, under FORCE_CUDA=1, builds
# every op twice (a CPU and a CUDA extension: 18) one after another, > 25 min on an H200 machine. Here each
# op's CUDA extension (which holds its CPU kernels too: FORCE_ONLY_CUDA=1) is compiled by its own
# `setup.py build_ext` process, JOBS at a time (default: all 9 at once), sm_90 only; then `bdist_wheel`
# finds them up to date and only packs. Prints "build rc=<status> after <s>s" last.
set -u
SDIST=$1 WHEELS=$2 JOBS=${3:-9}
t0=$SECONDS
SRC=$(mktemp -d /tmp/tc_src.XXXX)
tar xzf "$SDIST" -C "$SRC" --strip-components=1 || { echo "build rc=2 after 0s (unpack)"; exit 2; }
cd "$SRC"
# One extension per process: TC_ONLY=<op>.cpp keeps the glob's match for that op alone.
python3 - <<'PY' || { echo "build rc=2 after 0s (patch)"; exit 2; }
p = "setup.py"
s = open(p).read()
anchor = "main_files = [path for path in main_files if 'hip' not in path]"
assert anchor in s, "torch_cluster's setup.py changed: no anchor for the per-op filter"
s = s.replace(anchor, anchor + "\n    main_files = [p for p in main_files if os.getenv('TC_ONLY', '') in ('', osp.basename(p))]")
open(p, "w").write(s)
PY
export TORCH_CUDA_ARCH_LIST=9.0 FORCE_ONLY_CUDA=1
ls csrc/*.cpp | xargs -n1 basename | xargs -P "$JOBS" -I{} \
  bash -c 'TC_ONLY={} python3 setup.py -q build_ext > build_{}.log 2>&1 && echo "[tc] {} built after $((SECONDS))s" || { echo "[tc] {} FAILED"; tail -20 build_{}.log; exit 1; }'
rc=$?
if [ $rc -eq 0 ]; then
  python3 -m pip wheel --no-build-isolation --no-deps --no-cache-dir . -w "$WHEELS" > wheel.log 2>&1
  rc=$?; [ $rc -ne 0 ] && tail -20 wheel.log
fi
echo "build rc=$rc after $((SECONDS - t0))s"
