r"""One GPU call for the fused SA MLP + max kernels (dense6d_jax.models._fused_mlp).

  python -m experiments.check_fused_gpu            # checks + timings + tile sweep (~2-4 min)
  python -m experiments.check_fused_gpu --nosweep  # checks + timings only

(a) pallas vs xla values and every gradient at ToolFlowNet sizes (SA1: G = 16000, K = 64, widths
    64 -> 64 -> 128; SA2: G = 4000, K = 64, 128 -> 128 -> 256), max abs / max rel errors. Both sides
    use the GPU's default float32 matmul precision (TF32), so ~1e-3 relative differences are
    round-off; "xla tf32 vs highest" is printed as the yardstick.
(b) fwd and fwd+bwd times of grouped_mlp_max, pallas vs xla, best of --repeats (block_until_ready),
    with the device name.
(c) every check / timing / sweep entry is wrapped: a lowering or compile error is printed and the
    script goes on (exit status 0 unless nothing at all ran).
(d) --sweep: forward (tile, num_warps) and backward (tile, num_warps, programs) configurations per
    SA size, best first, so the defaults in `default_kernel_config` can be set from one run.
"""

from __future__ import annotations

import itertools
import time
import traceback

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax.models import _fused_mlp as fm

_REPEATS = flags.DEFINE_integer("repeats", 20, "timed calls per measurement (best is reported)")
_SWEEP = flags.DEFINE_bool("sweep", True, "sweep kernel tile sizes / warps / programs")
_SIZES = flags.DEFINE_list("sizes", ["sa1", "sa2"], "which SA sizes")
_KIMPL = flags.DEFINE_string("kernel_impl", "pallas", "impl under test (interpret: CPU smoke test)")
_G_SCALE = flags.DEFINE_float("g_scale", 1.0, "scale the number of centres G (CPU smoke tests)")

SIZES = {"sa1": (16000, 64, (64, 64, 128)), "sa2": (4000, 64, (128, 128, 256))}


def _problem(g, k, widths, seed=0):
  return fm.random_problem(g, k, widths, seed)


def _k(impl):
  return _KIMPL.value if impl == "pallas" else impl


def _fns(impl, kc=None):
  def fwd(h0, n, d):
    return fm.grouped_mlp_max(h0, n, d, impl=impl, kernel_config=kc)

  def fwd_bwd(h0, n, d, cot):
    out, vjp = jax.vjp(fwd, h0, n, d)
    return out, vjp(cot)

  return jax.jit(fwd), jax.jit(fwd_bwd)


def _best_time(fn, *args, repeats):
  jax.block_until_ready(fn(*args))   # compile + warm-up
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return best


def _guard(what, f, *args, **kwargs):
  try:
    return f(*args, **kwargs)
  except Exception as e:  # noqa: BLE001 - report and carry on (GPU time is paid per minute)
    msg = "".join(traceback.format_exception_only(type(e), e)).strip()
    print(f"  !! {what} failed: {msg[:1500]}", flush=True)
    return None


def _errors(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  err = np.max(np.abs(a - b))
  return err, err / max(np.max(np.abs(b)), 1e-30)


def _names(nl):
  return (["out", "dh0"] + [f"{k}{i}" for i in range(nl) for k in ("dscale", "dbias")]
          + [f"{k}{i + 1}" for i in range(nl) for k in ("dW", "db")])


def check(name, g, k, widths):
  print(f"\n== (a) {name}: G = {g}, K = {k}, widths {widths}: pallas vs xla", flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  res = {}
  for impl in ("xla", "pallas"):
    res[impl] = _guard(f"{name} {impl} fwd+bwd", lambda impl=impl: jax.device_get(
        _fns(_k(impl))[1](h0, n, d, cot)))
  with jax.default_matmul_precision("highest"):
    res["highest"] = _guard(f"{name} xla highest", lambda: jax.device_get(
        _fns("xla")[1](h0, n, d, cot)))
  names = _names(len(n))
  print("| array | pallas vs xla max abs | max rel | xla tf32 vs highest max rel |")
  print("|---|---|---|---|")
  if res["xla"] is None or res["pallas"] is None:
    return
  leaves = {kk: (jax.tree.leaves(v) if v is not None else None) for kk, v in res.items()}
  for i, nm in enumerate(names):
    ea, er = _errors(leaves["pallas"][i], leaves["xla"][i])
    yard = "-" if leaves["highest"] is None else \
        f"{_errors(leaves['xla'][i], leaves['highest'][i])[1]:.2e}"
    print(f"| {nm} | {ea:.3e} | {er:.3e} | {yard} |")
  if leaves["highest"] is not None:
    worst = max(_errors(leaves["pallas"][i], leaves["highest"][i])[1] for i in range(len(names)))
    print(f"pallas vs xla-highest: worst max rel {worst:.3e}")


def timing(name, g, k, widths, repeats):
  print(f"\n== (b) {name}: G = {g}, K = {k}, widths {widths}: times (best of {repeats})",
        flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  rows = {}
  for impl in ("xla", "pallas"):
    fwd, fb = _fns(_k(impl))
    tf = _guard(f"{name} {impl} fwd", _best_time, fwd, h0, n, d, repeats=repeats)
    tb = _guard(f"{name} {impl} fwd+bwd", _best_time, fb, h0, n, d, cot, repeats=repeats)
    rows[impl] = (tf, tb)
  h0_gb = h0.size * 4 / 1e9
  print(f"| impl | fwd ms | fwd+bwd ms | h0 GB/s fwd (one read) |")
  print("|---|---|---|---|")
  for impl, (tf, tb) in rows.items():
    f = lambda t: "FAILED" if t is None else f"{1e3 * t:.3f}"
    bw = "-" if tf is None else f"{h0_gb / tf:.0f}"
    print(f"| {impl} | {f(tf)} | {f(tb)} | {bw} |")
  if all(v is not None for v in (*rows["xla"], *rows["pallas"])):
    print(f"speed-up pallas/xla: fwd {rows['xla'][0] / rows['pallas'][0]:.2f}x, "
          f"fwd+bwd {rows['xla'][1] / rows['pallas'][1]:.2f}x")


def sweep(name, g, k, widths, repeats):
  print(f"\n== (d) {name}: kernel-config sweep (best of {repeats})", flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  base = fm.default_kernel_config(widths, k)
  print(f"default: {base}")
  fwd_rows = []
  for rows, warps in itertools.product((64, 128, 256), (4, 8)):
    kc = fm.KernelConfig(fwd_tile=max(1, rows // k), fwd_warps=warps, bwd_tile=base.bwd_tile,
                         bwd_warps=base.bwd_warps, bwd_programs=base.bwd_programs)
    t = _guard(f"fwd rows={rows} warps={warps}", _best_time, _fns(_k("pallas"), kc)[0], h0, n, d,
               repeats=repeats)
    fwd_rows.append((t, rows, warps))
  ok = sorted(r for r in fwd_rows if r[0] is not None)
  print("| fwd rows/tile | num_warps | fwd ms |\n|---|---|---|")
  for t, rows, warps in ok:
    print(f"| {rows} | {warps} | {1e3 * t:.3f} |")
  best_f = ok[0] if ok else (None, base.fwd_tile * k, base.fwd_warps)
  bwd_rows = []
  for rows, warps, progs in itertools.product((64, 128), (4, 8), (132, 264, 528)):
    kc = fm.KernelConfig(fwd_tile=max(1, best_f[1] // k), fwd_warps=best_f[2],
                         bwd_tile=max(1, rows // k), bwd_warps=warps, bwd_programs=progs)
    t = _guard(f"bwd rows={rows} warps={warps} programs={progs}", _best_time,
               _fns(_k("pallas"), kc)[1], h0, n, d, cot, repeats=repeats)
    bwd_rows.append((t, rows, warps, progs))
  ok = sorted(r for r in bwd_rows if r[0] is not None)
  print(f"| bwd rows/tile | num_warps | programs | fwd+bwd ms (fwd rows {best_f[1]}, "
        f"warps {best_f[2]}) |\n|---|---|---|---|")
  for t, rows, warps, progs in ok:
    print(f"| {rows} | {warps} | {progs} | {1e3 * t:.3f} |")


def main(argv):
  del argv
  dev = jax.devices()[0]
  print(f"device: {getattr(dev, 'device_kind', dev)} ({jax.default_backend()}), "
        f"jax {jax.__version__}; resolve_impl('auto') = {fm.resolve_impl('auto')}", flush=True)
  sizes = {nm: (max(1, int(SIZES[nm][0] * _G_SCALE.value)),) + SIZES[nm][1:] for nm in _SIZES.value}
  for name in _SIZES.value:
    g, k, widths = sizes[name]
    _guard(f"check {name}", check, name, g, k, widths)
    _guard(f"timing {name}", timing, name, g, k, widths, _REPEATS.value)
  if _SWEEP.value:
    for name in _SIZES.value:
      g, k, widths = sizes[name]
      _guard(f"sweep {name}", sweep, name, g, k, widths, max(5, _REPEATS.value // 2))
  print("\ndone.", flush=True)


if __name__ == "__main__":
  app.run(main)
