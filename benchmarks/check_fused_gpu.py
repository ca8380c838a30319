r"""One GPU call for the fused SA MLP + max kernels (dense6d_jax.models._fused_mlp).

  python -m benchmarks.check_fused_gpu              # (a) checks, (b) timings, (d) sweep (< 150 s)
  python -m benchmarks.check_fused_gpu --nosweep    # (a) + (b) only
  python -m benchmarks.check_fused_gpu --summary    # one SUMMARY line per level (+ the sweep's
                                                     #   BEST lines unless --nosweep)
  python -m benchmarks.check_fused_gpu --lower_only # CPU: lower every sweep config for CUDA
      [--triton_python=/path/to/python-with-triton]  #   (+ compile it for sm_90 with that Triton:
                                                     #   shared memory / registers / spills)
  CPU smoke test: --kernel_impl=interpret --g_scale=0.001 --repeats=2
  --first_channels=6: the first Dense layer on chip, as PointNet2Seg's SA1 runs it (x of 6 channels)

(a) pallas vs xla values and every gradient at ToolFlowNet sizes (SA1: G = 16000, K = 64, widths
    64 -> 64 -> 128; SA2: G = 4000, K = 64, 128 -> 128 -> 256), max abs / max rel errors. Both sides
    use the GPU's default float32 matmul precision (TF32), so ~1e-3 relative differences are
    round-off; "xla tf32 vs highest" is printed as the yardstick.
(b) fwd and fwd+bwd times of grouped_mlp_max with the default kernel config, pallas vs xla, best
    of --repeats (block_until_ready), with the device name.
(c) every check / timing / sweep entry is wrapped: a lowering or compile error is printed (first
    line) and the script goes on.
(d) sweep: per level, XLA's fwd+bwd is timed first (the ratio's baseline, same process), then each of
    `_fused_mlp.candidate_configs` (default first; tiles, warps, stages, hoisted weights, split last
    layer, column block, bf16 dots): compile (first call, timed), relative L2 error of every output and
    gradient against XLA's, best fwd+bwd time. Per-config limit --config_limit_s (a compile that ran
    past it is reported and not timed; timing stops at the limit) and a whole-sweep budget
    --sweep_budget_s (configs left when it runs out are listed as skipped). A table per level,
    best first, and one BEST line per level with the ratio to XLA's fwd+bwd.
"""

from __future__ import annotations

import os
import tempfile
import time
import traceback

from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from dense6d_jax.models import _fused_mlp as fm
from benchmarks import gpu_check
from experiments import cli

_REPEATS = flags.DEFINE_integer("repeats", 20, "timed calls per measurement (best is reported)")
_SWEEP = flags.DEFINE_bool("sweep", True, "sweep the candidate kernel configs")
_SUMMARY = flags.DEFINE_bool("summary", False, "only one SUMMARY line per level (+ BEST lines)")
_LOWER_ONLY = flags.DEFINE_bool("lower_only", False,
                                "CPU: lower every candidate config for CUDA (no GPU needed)")
_TRITON_PY = flags.DEFINE_string("triton_python", "",
                                 "with --lower_only: a python with the `triton` package, to compile "
                                 "each kernel for sm_90 and print shared memory / registers / spills")
_SIZES = flags.DEFINE_list("sizes", ["sa1", "sa2"], "which SA sizes")
_KIMPL = flags.DEFINE_string("kernel_impl", "pallas", "impl under test (interpret: CPU smoke test)")
_G_SCALE = flags.DEFINE_float("g_scale", 1.0, "scale the number of centres G (CPU smoke tests)")
_BUDGET = flags.DEFINE_float("sweep_budget_s", 130.0, "wall-clock budget of the whole sweep")
_CFG_LIMIT = flags.DEFINE_float("config_limit_s", 12.0, "per-config limit (compile + timing)")
_FIRST = flags.DEFINE_integer("first_channels", 0, "> 0: the first Dense layer on chip "
                              "(grouped_mlp_max first=(W0, b0)) with an input of this many channels, "
                              "as PointNet2Seg's SA1 runs it (6: one-hot classes + relative position)")
_MAX_CONFIGS = flags.DEFINE_integer("max_configs", 0, "sweep at most this many configs per level "
                                    "(0: all candidates)")

SIZES = {"sa1": (16000, 64, (64, 64, 128)), "sa2": (4000, 64, (128, 128, 256))}


def _problem(g, k, widths, seed=0):
  """(h0, norms, denses, cotangent); with --first_channels C: (x (G, K, C), norms, (denses, (W0, b0)),
  cotangent), the first layer's input and params riding in the third argument (so every function
  below differentiates them too)."""
  h0, n, d, cot = fm.random_problem(g, k, widths, seed)
  if not _FIRST.value:
    return h0, n, d, cot
  x, w0, b0 = fm.random_first_layer(g, k, _FIRST.value, widths[0], seed + 1)
  return x, n, (d, (w0, b0)), cot


def _grouped(h0, n, d, impl, kc):
  """grouped_mlp_max on a `_problem`'s arguments (with --first_channels, d = (denses, first))."""
  if _FIRST.value:
    d, first = d
    return fm.grouped_mlp_max(h0, n, d, first=first, impl=impl, kernel_config=kc)
  return fm.grouped_mlp_max(h0, n, d, impl=impl, kernel_config=kc)


def _k(impl):
  return _KIMPL.value if impl == "pallas" else impl


def _fns(impl, kc=None):
  def fwd(h0, n, d):
    return _grouped(h0, n, d, impl, kc)

  def fwd_bwd(h0, n, d, cot):
    out, vjp = jax.vjp(fwd, h0, n, d)
    return out, vjp(cot)

  return jax.jit(fwd), jax.jit(fwd_bwd)


def _best_time(fn, *args, repeats, limit_s=None):
  """Best of `repeats` timed calls after one warm-up call (which compiles); with limit_s, stops
  early once the calls so far took that long."""
  jax.block_until_ready(fn(*args))   # compile + warm-up
  best, t_start = float("inf"), time.perf_counter()
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
    if limit_s is not None and time.perf_counter() - t_start > limit_s:
      break
  return best


def _first_line(e):
  msg = "".join(traceback.format_exception_only(type(e), e)).strip()
  lines = [ln for ln in msg.splitlines() if ln.strip()]
  # XLA / Triton errors put the useful part (e.g. "shared memory ... requested") after a header.
  for ln in lines:
    if any(s in ln for s in ("shared memory", "out of resource", "Resource", "error:")):
      return ln.strip()[:300]
  return (lines[0] if lines else repr(e))[:300]


_guard = gpu_check.guard


def _errors(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  err = np.max(np.abs(a - b))
  return err, err / max(np.max(np.abs(b)), 1e-30)


def _worst_rel(got, ref):
  """Max over all outputs/gradients of the relative L2 error |a - b| / |b|, on the device. (Max-abs
  errors are dominated by argmax flips between near-tied neighbours, ~0.1 of max|dh0| between any
  two TF32 implementations; a wrong kernel is O(1) in L2.)"""
  worst = 0.0
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
    e = jnp.linalg.norm((a - b).ravel()) / jnp.maximum(jnp.linalg.norm(b.ravel()), 1e-30)
    worst = max(worst, float(e))
  return worst


def _names(nl):
  first = ["dW0", "db0"] if _FIRST.value else []
  return (["out", "dx (0: data)" if _FIRST.value else "dh0"]
          + [f"{k}{i}" for i in range(nl) for k in ("dscale", "dbias")]
          + [f"{k}{i + 1}" for i in range(nl) for k in ("dW", "db")] + first)


def _short(kc: fm.KernelConfig, k: int) -> str:
  """A config in one short token string (rows = tile x K)."""
  progs = "all" if kc.bwd_programs >= fm.ONE_TILE_PER_PROGRAM else kc.bwd_programs
  s = f"fwd r{kc.fwd_tile * k}w{kc.fwd_warps}"
  if kc.fwd_col_block:
    s += f"cb{kc.fwd_col_block}"
  s += (f" | bwd r{kc.bwd_tile * k} w{kc.bwd_warps} s{kc.num_stages} p{progs} cb{kc.col_block}")
  s += " split" if kc.split_last else " nosplit"
  if kc.hoist_weights:
    s += " hoist"
  if kc.reload_h0:
    s += " reload"
  if kc.split_last and (kc.wgrad_tile or kc.wgrad_warps or kc.wgrad_programs):
    s += (f" (wgrad r{(kc.wgrad_tile or kc.bwd_tile) * k} w{kc.wgrad_warps or kc.bwd_warps}"
          f" p{kc.wgrad_programs or 'auto'})")
  if kc.dot_dtype != "float32":
    s += " bf16"
  return s


def _smem(widths, k, kc):
  return " ".join(f"{f.kernel} {f.smem_bytes / 1024:.0f}K/{f.regs}r"
                  for f in fm.kernel_footprints(widths, k, kc))


def check(name, g, k, widths, quiet=False):
  if not quiet:
    print(f"\n== (a) {name}: G = {g}, K = {k}, widths {widths}: pallas vs xla", flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  res = {}
  for impl in ("xla", "pallas"):
    res[impl] = _guard(f"{name} {impl} fwd+bwd", lambda impl=impl: jax.device_get(
        _fns(_k(impl))[1](h0, n, d, cot)))
  with jax.default_matmul_precision("highest"):
    res["highest"] = _guard(f"{name} xla highest", lambda: jax.device_get(
        _fns("xla")[1](h0, n, d, cot)))
  if res["xla"] is None or res["pallas"] is None:
    return None
  names = _names(len(n))
  leaves = {kk: (jax.tree.leaves(v) if v is not None else None) for kk, v in res.items()}
  worst = max(_errors(leaves["pallas"][i], leaves["xla"][i])[1] for i in range(len(names)))
  if not quiet:
    print("| array | pallas vs xla max abs | max rel | xla tf32 vs highest max rel |")
    print("|---|---|---|---|")
    for i, nm in enumerate(names):
      ea, er = _errors(leaves["pallas"][i], leaves["xla"][i])
      yard = "-" if leaves["highest"] is None else \
          f"{_errors(leaves['xla'][i], leaves['highest'][i])[1]:.2e}"
      print(f"| {nm} | {ea:.3e} | {er:.3e} | {yard} |")
    if leaves["highest"] is not None:
      w_h = max(_errors(leaves["pallas"][i], leaves["highest"][i])[1] for i in range(len(names)))
      print(f"pallas vs xla-highest: worst max rel {w_h:.3e}")
  return worst


def timing(name, g, k, widths, repeats, quiet=False):
  if not quiet:
    print(f"\n== (b) {name}: G = {g}, K = {k}, widths {widths}: times (best of {repeats}), "
          f"default config {_short(fm.default_kernel_config(widths, k), k)}", flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  rows = {}
  for impl in ("xla", "pallas"):
    fwd, fb = _fns(_k(impl))
    tf = _guard(f"{name} {impl} fwd", _best_time, fwd, h0, n, d, repeats=repeats)
    tb = _guard(f"{name} {impl} fwd+bwd", _best_time, fb, h0, n, d, cot, repeats=repeats)
    rows[impl] = (tf, tb)
  if not quiet:
    h0_gb = h0.size * 4 / 1e9
    print("| impl | fwd ms | fwd+bwd ms | h0 GB/s fwd (one read) |")
    print("|---|---|---|---|")
    for impl, (tf, tb) in rows.items():
      f = lambda t: "FAILED" if t is None else f"{1e3 * t:.3f}"
      bw = "-" if tf is None else f"{h0_gb / tf:.0f}"
      print(f"| {impl} | {f(tf)} | {f(tb)} | {bw} |")
    if all(v is not None for v in (*rows["xla"], *rows["pallas"])):
      print(f"speed-up pallas/xla: fwd {rows['xla'][0] / rows['pallas'][0]:.2f}x, "
            f"fwd+bwd {rows['xla'][1] / rows['pallas'][1]:.2f}x")
  return rows


def sweep(name, g, k, widths, repeats, budget_s):
  """Times every candidate config's fwd+bwd against XLA's, within budget_s; returns the best row."""
  t_level = time.perf_counter()
  print(f"\n== (d) {name}: G = {g}, K = {k}, widths {widths}: config sweep (best of {repeats}, "
        f"budget {budget_s:.0f} s, per config {_CFG_LIMIT.value:.0f} s)", flush=True)
  h0, n, d, cot = _problem(g, k, widths)
  ref = None
  try:
    fb_x = _fns("xla")[1]
    ref = fb_x(h0, n, d, cot)
    t_xla = _best_time(fb_x, h0, n, d, cot, repeats=repeats, limit_s=_CFG_LIMIT.value)
  except Exception as e:  # noqa: BLE001
    print(f"  !! xla fwd+bwd failed: {_first_line(e)}", flush=True)
    t_xla = None
  cands = fm.candidate_configs(widths, k)
  if _MAX_CONFIGS.value:
    cands = cands[:_MAX_CONFIGS.value]
  rows, skipped = [], []
  for i, kc in enumerate(cands):
    if time.perf_counter() - t_level > budget_s:
      skipped.append(kc)
      continue
    fb = _fns(_k("pallas"), kc)[1]
    t0 = time.perf_counter()
    try:
      out = fb(h0, n, d, cot)
      jax.block_until_ready(out)
      t_compile = time.perf_counter() - t0
      err = _worst_rel(out, ref) if ref is not None else float("nan")
      if t_compile > _CFG_LIMIT.value:
        rows.append((None, kc, t_compile, err, f"compile {t_compile:.1f} s > limit: not timed"))
        continue
      t = _best_time(fb, h0, n, d, cot, repeats=repeats,
                     limit_s=max(0.5, _CFG_LIMIT.value - t_compile))
      rows.append((t, kc, t_compile, err, ""))
    except Exception as e:  # noqa: BLE001 - a config that does not compile is skipped
      rows.append((None, kc, time.perf_counter() - t0, float("nan"), "FAILED: " + _first_line(e)))
    print(f"  [{i}] {_short(kc, k)}: "
          + (f"{1e3 * rows[-1][0]:.3f} ms" if rows[-1][0] else rows[-1][4]), flush=True)
  ok = sorted((r for r in rows if r[0] is not None), key=lambda r: r[0])
  bad = [r for r in rows if r[0] is None]
  xla_s = "FAILED" if t_xla is None else f"{1e3 * t_xla:.3f}"
  print(f"\n{name}: xla fwd+bwd {xla_s} ms (same run)")
  print("| # | config | fwd+bwd ms | xla / this | worst L2 rel err vs xla | compile s | smem est |")
  print("|---|---|---|---|---|---|---|")
  for t, kc, tc, err, _ in ok:
    ratio = "-" if t_xla is None else f"{t_xla / t:.2f}x"
    print(f"| {cands.index(kc)} | {_short(kc, k)} | {1e3 * t:.3f} | {ratio} | {err:.1e} | "
          f"{tc:.1f} | {_smem(widths, k, kc)} |")
  for t, kc, tc, err, why in bad:
    print(f"| {cands.index(kc)} | {_short(kc, k)} | - | - | {err:.1e} | {tc:.1f} | {why} |")
  for kc in skipped:
    print(f"| {cands.index(kc)} | {_short(kc, k)} | skipped (sweep budget) | | | | |")
  best = None
  for label, pool in (("float32 dots", [r for r in ok if r[1].dot_dtype == "float32"]),
                      ("bf16 dots, ~5e-2 L2 gradient error", [r for r in ok
                                                             if r[1].dot_dtype != "float32"])):
    if not pool:
      print(f"BEST {name} ({label}): none ran (xla {xla_s} ms)", flush=True)
      continue
    t, kc, _, err, _ = pool[0]
    best = best or pool[0]
    ratio = "-" if t_xla is None else f"{t_xla / t:.2f}x"
    print(f"BEST {name} ({label}): {1e3 * t:.3f} ms fwd+bwd vs xla {xla_s} ms = {ratio} "
          f"(worst L2 rel err {err:.1e}; sweep {time.perf_counter() - t_level:.0f} s) [{_short(kc, k)}] "
          f"{kc}", flush=True)
  return best


def summary(name, g, k, widths, repeats):
  err = _guard(f"check {name}", check, name, g, k, widths, quiet=True)
  rows = _guard(f"timing {name}", timing, name, g, k, widths, repeats, quiet=True) or {}
  f = lambda t: "FAILED" if t is None else f"{1e3 * t:.3f}"
  x, p = rows.get("xla", (None, None)), rows.get("pallas", (None, None))
  ratio = lambda a, b: "-" if a is None or b is None else f"{a / b:.2f}x"
  err_s = "FAILED" if err is None else f"{err:.1e}"
  print(f"SUMMARY {name} G={g} K={k} widths={widths}: xla fwd {f(x[0])} fwd+bwd {f(x[1])} ms | "
        f"pallas fwd {f(p[0])} ({ratio(x[0], p[0])}) fwd+bwd {f(p[1])} ({ratio(x[1], p[1])}) ms | "
        f"worst rel err vs xla {err_s} | default {_short(fm.default_kernel_config(widths, k), k)} "
        f"| est {_smem(widths, k, fm.default_kernel_config(widths, k))}", flush=True)


# ----------------------------------------------------------------------------- CPU: lowering only



def lower_only(name, g, k, widths, triton_python):
  """Lowers fwd and fwd+bwd of every candidate for CUDA on this (CPU) machine; with a Triton
  install, compiles each Triton kernel for sm_90 (Triton's own pipeline, as XLA's GPU compiler
  runs it) and prints its shared memory, registers and spill bytes next to the estimate."""
  f32 = jnp.float32
  h0 = jax.ShapeDtypeStruct((g, k, _FIRST.value or widths[0]), f32)
  norms = [(jax.ShapeDtypeStruct((a,), f32),) * 2 for a in widths[:-1]]
  denses = [(jax.ShapeDtypeStruct((a, b), f32), jax.ShapeDtypeStruct((b,), f32))
            for a, b in zip(widths[:-1], widths[1:])]
  if _FIRST.value:
    denses = (denses, (jax.ShapeDtypeStruct((_FIRST.value, widths[0]), f32),
                       jax.ShapeDtypeStruct((widths[0],), f32)))
  print(f"\n== {name}: G = {g}, K = {k}, widths {widths}: lowering for CUDA", flush=True)
  tmp = tempfile.mkdtemp(prefix=f"fused_{name}_")
  jobs = []
  for i, kc in enumerate(fm.candidate_configs(widths, k)):
    def fwd(h, n, d, kc=kc):
      return _grouped(h, n, d, "pallas", kc)

    def fwd_bwd(h, n, d):
      out, vjp = jax.vjp(fwd, h, n, d)
      return out, vjp(jnp.ones_like(out))

    t0 = time.perf_counter()
    with gpu_check.capture_triton_modules() as captured:
      try:
        fm.lower_for_cuda(fwd, h0, norms, denses)
        captured.clear()   # keep fwd+bwd's kernels (its forward also writes the argmax)
        text = fm.lower_for_cuda(fwd_bwd, h0, norms, denses).mlir_module()
        n_calls = text.count("__gpu$xla.gpu.triton") + text.count("triton_kernel_call")
        status = f"ok ({n_calls} Triton calls in fwd+bwd, {time.perf_counter() - t0:.1f} s)"
      except Exception as e:  # noqa: BLE001
        status = "FAILED: " + _first_line(e)
    print(f"  [{i}] {_short(kc, k)}: {status} | est {_smem(widths, k, kc)}", flush=True)
    warps = {"grouped_mlp_max_fwd": kc.fwd_warps, "grouped_mlp_max_bwd": kc.bwd_warps,
             "grouped_mlp_max_wgrad": kc.wgrad_warps or kc.bwd_warps}
    for m in captured:
      kname = m.split("module @", 1)[1].split()[0]
      path = os.path.join(tmp, f"{name}_{i}_{kname}.ttir")
      with open(path, "w") as f:
        f.write(m)
      jobs.append((i, kname, path, warps[kname], kc.num_stages))
  if not triton_python:
    return
  print(f"  compiling {len(jobs)} Triton kernels for sm_90 with {triton_python} ...", flush=True)
  res = gpu_check.compile_for_sm90(triton_python, [(p, w, s) for _, _, p, w, s in jobs])
  cands = fm.candidate_configs(widths, k)
  print("| # | kernel | triton smem KiB | estimate KiB | registers | spill B |")
  print("|---|---|---|---|---|---|")
  for i, kname, path, _, _ in jobs:
    kind = kname.replace("grouped_mlp_max_", "")
    est = {f.kernel: f for f in fm.kernel_footprints(widths, k, cands[i])}[kind]
    v = res.get(path, ["?", "?", "?"])
    smem = "ERROR " + " ".join(v[1:]) if v[0] == "ERROR" else (
        f"{int(v[0]) / 1024:.1f}" if v[0].isdigit() else "?")
    print(f"| {i} | {kind} | {smem} | {est.smem_bytes / 1024:.1f} | {v[1] if len(v) > 1 else '?'} "
          f"| {v[2] if len(v) > 2 else '?'} |", flush=True)


def main(argv):
  del argv
  dev = jax.devices()[0]
  print(f"device: {getattr(dev, 'device_kind', dev)} ({jax.default_backend()}), "
        f"jax {jax.__version__}; resolve_impl('auto') = {fm.resolve_impl('auto')}", flush=True)
  sizes = {nm: (max(1, int(SIZES[nm][0] * _G_SCALE.value)),) + SIZES[nm][1:] for nm in _SIZES.value}
  if _LOWER_ONLY.value:
    for name in _SIZES.value:
      _guard(f"lower {name}", lower_only, name, *sizes[name], _TRITON_PY.value)
    print("\ndone.", flush=True)
    return
  t0 = time.perf_counter()
  for name in _SIZES.value:
    g, k, widths = sizes[name]
    if _SUMMARY.value:
      summary(name, g, k, widths, _REPEATS.value)
      continue
    _guard(f"check {name}", check, name, g, k, widths)
    _guard(f"timing {name}", timing, name, g, k, widths, _REPEATS.value)
  if _SWEEP.value:
    t_sweep = time.perf_counter()
    for i, name in enumerate(_SIZES.value):
      g, k, widths = sizes[name]
      left = _BUDGET.value - (time.perf_counter() - t_sweep)
      _guard(f"sweep {name}", sweep, name, g, k, widths, max(5, _REPEATS.value // 2),
             left / (len(_SIZES.value) - i))
    print(f"sweep total {time.perf_counter() - t_sweep:.0f} s", flush=True)
  print(f"\ndone ({time.perf_counter() - t0:.0f} s).", flush=True)


if __name__ == "__main__":
  cli.app_run(main)
